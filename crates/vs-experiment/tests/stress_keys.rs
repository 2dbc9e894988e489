//! The stress knobs as run-config keys (issue 36): `[task.stress]` parses, its bad values are
//! errors naming the key, and the default config serializes as before (no `stress` key).

use vs_experiment::config::RunConfig;
use vs_experiment::validate::limits;

#[test]
fn stress_keys_parse_and_bad_values_name_the_key() {
    let base = RunConfig::default();
    let cfg = RunConfig::from_toml_over(
        "[task]\ncar_speed = 2.5\n[task.stress]\naction_delay = 2\nimage_noise = 8.0\nexposure = 0.5\n",
        &base,
    )
    .unwrap();
    assert_eq!(cfg.task.stress.action_delay, 2);
    assert_eq!(
        (cfg.task.stress.image_noise, cfg.task.stress.exposure),
        (8.0, 0.5)
    );
    assert_eq!(cfg.task.car_speed, 2.5);
    cfg.validate().unwrap();
    assert!(RunConfig::from_toml_over("[task.stress]\nlatency = 1\n", &base).is_err());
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
        let c = RunConfig::from_toml_over(toml, &base).unwrap();
        let e = c.validate().unwrap_err();
        assert_eq!(e.key, key, "{toml}: {e}");
        assert!(e.to_string().contains(key), "{e}");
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
    let stressed = RunConfig::from_toml_over("[task.stress]\nimage_noise = 1.0\n", &base).unwrap();
    assert_ne!(
        vs_experiment::artifacts::cache_keys(&stressed, "fp").unwrap()[0],
        keys[0]
    );
}

/// The default run's data key (the key the task enters), as before the stress knobs existed:
/// the data set `runs/cache/data-ac80200e8e0b942c` was built before them, and the main job's
/// config gives that key with them (2026-12-24).
const EXPECTED_DATA_KEY: &str = "ac80200e8e0b942c";
