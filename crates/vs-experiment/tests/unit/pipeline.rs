//! The unit tests of `pipeline` (src/pipeline.rs), through its public interface.

use std::path::{Path, PathBuf};

use vs_experiment::pipeline::*;

#[test]
fn the_model_path_is_relative_to_the_run_directory() {
    let rel = |p: &str, d: &str| relative_to(Path::new(p), Path::new(d)).unwrap();
    assert_eq!(
        rel("/w/runs/cache/ab/model.safetensors", "/w/runs/run-1"),
        PathBuf::from("../cache/ab/model.safetensors")
    );
    assert_eq!(
        rel("/w/runs/run-1/model.safetensors", "/w/runs/run-1"),
        PathBuf::from("model.safetensors")
    );
    assert_eq!(
        rel("/tmp/c/m.safetensors", "/w/runs/a/b"),
        PathBuf::from("../../../../tmp/c/m.safetensors")
    );
    // Relative inputs are taken from the working directory.
    let cwd = std::env::current_dir().unwrap();
    assert_eq!(
        relative_to(Path::new("cache/m"), &cwd.join("runs/r")).unwrap(),
        PathBuf::from("../../cache/m")
    );
}
