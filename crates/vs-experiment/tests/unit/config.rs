//! The unit tests of `config` (src/config.rs), through its public interface.

use vs_dynamics::ServoSpec;
use vs_experiment::config::*;

/// The error of the config file `text` (over the base config), as its message.
fn error_of(text: &str) -> String {
    RunConfig::from_toml(text).unwrap_err().to_string()
}

#[test]
fn a_config_file_changes_only_its_keys_of_the_base() {
    let base = RunConfig::default();
    let c = RunConfig::from_toml_over("n_test = 7\n[fqi]\nnu = 0.5\n", &base).unwrap();
    let mut want = base.clone();
    want.n_test = 7;
    want.fqi.nu = 0.5;
    assert_eq!(c, want);
    assert_eq!(RunConfig::from_toml_over("", &base).unwrap(), base);
    // Unknown keys, at any depth, are named.
    let e = RunConfig::from_toml_over("n_tset = 1\n[fqi]\ngama = 0.5\n", &base).unwrap_err();
    let OverrideError::UnknownKeys { keys, valid } = &e else {
        panic!("{e}")
    };
    assert_eq!(keys, &["fqi.gama".to_string(), "n_tset".to_string()]);
    assert!(valid.contains(&"gamma".to_string()), "{valid:?}");
    assert!(
        e.to_string()
            .starts_with("unknown parameter `fqi.gama`, `n_tset`; valid in `fqi`: "),
        "{e}"
    );
    // A wrong type names its line.
    let e = error_of("\nn_test = \"many\"\n");
    assert!(e.starts_with("line 2 (n_test = \"many\"): "), "{e}");
}

/// configs/paper.toml is the paper's settings over the base: the library default of the
/// sessions before the base became the main job's, field for field.
#[test]
fn the_paper_config_is_the_papers_settings_over_the_base() {
    let base = RunConfig::default();
    let paper = RunConfig::paper();
    let want = RunConfig {
        features: "pixels".into(),
        methods: vec![
            Method::Zero,
            Method::Unweighted,
            Method::CemUnweighted,
            Method::Fqi,
        ],
        servo: ServoSpec::paper(),
        data: DataParams {
            trajectories: 100,
            ..base.data.clone()
        },
        ..base.clone()
    };
    assert_eq!(paper, want);
    assert_eq!(
        DataParams::default().trajectories,
        100,
        "the paper's data set"
    );
    // The base is the main job's.
    assert_eq!(base.features, DEFAULT_RUN_FEATURES);
    assert_eq!(base.servo, main_job_servo());
    assert_eq!(base.data.trajectories, MAIN_JOB_DATA_TRAJECTORIES);
    assert_eq!(
        base.methods,
        [
            Method::Zero,
            Method::Unweighted,
            Method::Fqi,
            Method::LambdaSearch
        ]
    );
}

/// The servo is one table; a config written for a run reads back to the same servo
/// whatever the base, and the keys of the earlier format say where they went.
#[test]
fn the_servo_is_one_table_and_moved_keys_say_where_they_went() {
    let base = RunConfig::default();
    let c = RunConfig::from_toml("[servo]\nmode = \"exact\"\nwindow = 0.0625\nfeedforward = 0\n")
        .unwrap();
    assert_eq!(
        c.servo,
        "mode=exact,window=0.0625,feedforward=0".parse().unwrap()
    );
    let written = toml::to_string(&RunConfig::paper()).unwrap();
    assert!(written.contains("[servo]"), "{written}");
    assert_eq!(
        RunConfig::from_toml_over(&written, &base).unwrap(),
        RunConfig::paper()
    );
    for (old, new) in [
        ("servo_window = 0.1\n", "servo.window"),
        ("servo_feedforward = 0.1\n", "servo.feedforward"),
        ("[fqi]\nmode = \"Exact\"\n", "servo.mode"),
        ("[cem]\nmode = \"Clip\"\n", "servo.mode"),
    ] {
        let e = error_of(old);
        assert!(e.contains(new), "{old}: {e}");
    }
    // The old spelling of the exact box solve reads as it, and says so.
    let _ = vs_dynamics::servo::take_spelling_notes();
    let c = RunConfig::from_toml("[servo]\nmode = \"box\"\n").unwrap();
    assert_eq!(c.servo.mode, vs_dynamics::servo::BoxMode::Exact);
    assert_eq!(
        vs_dynamics::servo::take_spelling_notes(),
        [vs_dynamics::servo::BOX_SPELLING_NOTE]
    );
    let e = error_of("[servo]\nwindw = 0.1\n");
    assert!(e.contains("servo.windw"), "{e}");
}

#[test]
fn overlay_merges_nested_objects_and_refuses_unknown_keys() {
    let base = RunConfig::default();
    let c = overlay(
        &base,
        serde_json::json!({"fqi": {"gamma": 0.5}, "strips": 0}),
    )
    .unwrap();
    assert_eq!((c.fqi.gamma, c.strips, c.fqi.nu), (0.5, 0, base.fqi.nu));
    let e = overlay(&base, serde_json::json!({"fqi": {"gama": 0.5}})).unwrap_err();
    assert!(matches!(&e, OverrideError::UnknownKeys { keys, .. } if keys == &["fqi.gama"]));
    assert!(overlay(&base, serde_json::json!({"n_test": "x"})).is_err());
}

#[test]
fn method_keys_are_the_serde_names_and_parse_back() {
    for m in Method::ALL {
        assert_eq!(serde_json::to_value(m).unwrap(), serde_json::json!(m.key()));
        assert_eq!(m.key().parse::<Method>(), Ok(m));
    }
    assert!("cem_unweighted".parse::<Method>().is_err());
}
