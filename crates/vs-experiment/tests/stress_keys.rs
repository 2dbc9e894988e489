//! The stress knobs as run-config keys (issue 36): `[task.stress]` parses, its bad values are
//! errors naming the key, and the default config serializes as before (no `stress` key).

mod common;

use common::{config, refused};
use vs_experiment::config::RunConfig;
use vs_experiment::validate::limits;

#[test]
fn stress_keys_parse_and_bad_values_name_the_key() {
    let base = RunConfig::default();
    let cfg = config(
        "[task]\ncar_speed = 2.5\n[task.stress]\naction_delay = 2\nimage_noise = 8.0\nexposure = 0.5\n",
    );
    assert_eq!(cfg.task.stress.action_delay, 2);
    assert_eq!(
        (cfg.task.stress.image_noise, cfg.task.stress.exposure),
        (8.0, 0.5)
    );
    assert_eq!(cfg.task.car_speed, 2.5);
    cfg.validate().unwrap();
    assert!(RunConfig::from_toml("[task.stress]\nlatency = 1\n").is_err());
    for (key, toml) in [
        (
            "task.stress.action_delay",
            "[task.stress]\naction_delay = 51\n",
        ),
        (
            "task.stress.image_noise",
            "[task.stress]\nimage_noise = -1.0\n",
        ),
        (
            "task.stress.image_noise",
            "[task.stress]\nimage_noise = 200.0\n",
        ),
        ("task.stress.exposure", "[task.stress]\nexposure = 0.0\n"),
        ("task.stress.exposure", "[task.stress]\nexposure = 20.0\n"),
        ("task.car_speed", "[task]\ncar_speed = -4.0\n"),
    ] {
        refused(toml, key);
    }
    assert_eq!(*limits::ACTION_DELAY.end(), 50);
    // The default config writes the knobs (so that they are known keys) ...
    let text = toml::to_string(&base).unwrap();
    assert!(text.contains("[task.stress]"), "{text}");
    assert_eq!(RunConfig::from_toml_over(&text, &base).unwrap(), base);
    // ... but the paper's task hashes as before they existed: its cache keys are unchanged.
    let keys = vs_experiment::artifacts::cache_keys(&base, "fp").unwrap();
    assert_eq!(
        keys[0], EXPECTED_DATA_KEY,
        "the default run's data key changed"
    );
    let stressed = config("[task.stress]\nimage_noise = 1.0\n");
    assert_ne!(
        vs_experiment::artifacts::cache_keys(&stressed, "fp").unwrap()[0],
        keys[0]
    );
}

/// The default run's data key (the key the task enters), as before the stress knobs existed:
/// the data set `runs/cache/data-ac80200e8e0b942c` was built before them, and the main job's
/// config gives that key with them (2026-12-24).
const EXPECTED_DATA_KEY: &str = "ac80200e8e0b942c";

/// `task.stress.traffic` (distractor cars): parses, 13 is an error naming the key, and a
/// config without traffic, stressed or not, hashes exactly as before the knob existed (the
/// data key leaves `traffic = 0` out).
#[test]
fn traffic_key_parses_is_checked_and_leaves_old_keys_alone() {
    let base = RunConfig::default();
    let cfg = config("[task.stress]\ntraffic = 8\n");
    assert_eq!(cfg.task.stress.traffic, 8);
    cfg.validate().unwrap();
    assert_eq!(*limits::TRAFFIC.end(), 12);
    let e = refused("[task.stress]\ntraffic = 13\n", "task.stress.traffic");
    assert!(e.to_string().contains("0..=12"), "{e}");
    // The default config names the knob (a known key) and keeps its cache key.
    let text = toml::to_string(&base).unwrap();
    assert!(text.contains("traffic = 0"), "{text}");
    assert_eq!(RunConfig::from_toml_over(&text, &base).unwrap(), base);
    let keys = vs_experiment::artifacts::cache_keys(&base, "fp").unwrap();
    assert_eq!(keys[0], EXPECTED_DATA_KEY);
    // A stressed config without traffic: the same key with the knob spelt out as 0.
    let noisy = config("[task.stress]\nimage_noise = 1.0\n");
    let noisy0 = config("[task.stress]\nimage_noise = 1.0\ntraffic = 0\n");
    let k = vs_experiment::artifacts::cache_keys(&noisy, "fp").unwrap();
    assert_eq!(
        k,
        vs_experiment::artifacts::cache_keys(&noisy0, "fp").unwrap()
    );
    // Traffic goes on over a stressed base too (its known keys name the knob).
    let noisy_text = toml::to_string(&noisy).unwrap();
    assert!(noisy_text.contains("traffic = 0"), "{noisy_text}");
    let both = RunConfig::from_toml_over(
        "[task.stress]
traffic = 2
",
        &noisy,
    )
    .unwrap();
    assert_eq!(
        (both.task.stress.traffic, both.task.stress.image_noise),
        (2, 1.0)
    );
    assert_eq!(
        k[0], EXPECTED_NOISY_DATA_KEY,
        "a stressed run's data key changed"
    );
    // Traffic is its own data set.
    let busy = vs_experiment::artifacts::cache_keys(&cfg, "fp").unwrap();
    assert_ne!(busy[0], keys[0]);
    assert_ne!(busy[0], k[0]);
    let text = toml::to_string(&cfg).unwrap();
    assert!(text.contains("traffic = 8"), "{text}");
    assert_eq!(RunConfig::from_toml_over(&text, &base).unwrap(), cfg);
}

/// The data key of the default run with `[task.stress] image_noise = 1.0`: its task JSON is
/// the one from before `traffic` existed (the key strips `,"traffic":0`; vs-sim's `stress`
/// unit tests pin that the knob is written last).
const EXPECTED_NOISY_DATA_KEY: &str = "57561bdee7838513";
