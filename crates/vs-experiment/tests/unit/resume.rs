//! The unit tests of `resume` (src/resume.rs), through its public interface.

use std::path::PathBuf;
use vs_experiment::config::RunConfig;
use vs_experiment::resume::*;

fn state() -> RunState {
    RunState {
        requested: RunConfig::default(),
        cache: "cache".into(),
        kind: "pixels".into(),
        fingerprint: "pixels".into(),
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vs-rundir-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_run_directory_is_exclusive_and_reopens_with_its_state() {
    let root = tmp("lock");
    let dir = RunDir::start(&root, &state()).unwrap();
    assert!(RunDir::start(&root, &state()).is_err());
    assert!(RunDir::reopen(&root).is_err());
    dir.save_json("method-zero.json", &[1.5f64, 0.1 + 0.2])
        .unwrap();
    assert!(dir.made_progress());
    drop(dir);
    let (dir, s) = RunDir::reopen(&root).unwrap();
    assert_eq!(s, state());
    let v: Vec<f64> = dir.load_json("method-zero.json").unwrap().unwrap();
    assert_eq!(v, [1.5, 0.1 + 0.2]);
    assert!(dir
        .load_json::<Vec<f64>>("method-fqi.json")
        .unwrap()
        .is_none());
    std::fs::write(dir.path("learn-fqi.json"), "{trunc").unwrap();
    assert!(dir.load_json::<Vec<f64>>("learn-fqi.json").is_err());
    assert!(dir
        .load_json_or_restart::<Vec<f64>>("learn-fqi.json")
        .is_none());
    dir.finish().unwrap();
    assert!(!root.join(CHECKPOINTS).exists());
    assert!(RunDir::reopen(&root).is_err());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_failed_run_without_progress_leaves_nothing_with_progress_it_stays() {
    let root = tmp("fail");
    let dir = RunDir::start(&root, &state()).unwrap();
    let e = dir.fail(anyhow::anyhow!("renderer missing"));
    assert_eq!(e.to_string(), "renderer missing");
    assert!(!root.exists(), "a failed start left {}", root.display());
    // An existing directory keeps what was there before.
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(root.join("notes.txt"), "mine").unwrap();
    let dir = RunDir::start(&root, &state()).unwrap();
    std::fs::write(root.join("config.toml"), "n_test = 3").unwrap();
    drop(dir.fail(anyhow::anyhow!("boom")));
    assert!(root.join("notes.txt").exists());
    assert!(!root.join("config.toml").exists() && !root.join(CHECKPOINTS).exists());
    // With progress the directory stays, and the error says how to continue.
    let dir = RunDir::start(&root, &state()).unwrap();
    dir.save_json("learn-fqi.json", &1).unwrap();
    let e = format!("{:#}", dir.fail(anyhow::anyhow!("killed")));
    assert!(e.contains("--resume") && e.ends_with("killed"), "{e}");
    assert!(RunDir::reopen(&root).is_ok());
    std::fs::remove_dir_all(&root).unwrap();
}
