//! Shared by vs-cli's integration tests: the tiny pixel run config (a short horizon, a few
//! trajectories and iterations) that the reliability tests run and the config fuzzer edits,
//! the stress test's shorter variant, and the helpers every binary-driving test needs (each
//! test crate uses some of them, hence the `dead_code` allowances).

use std::process::{Command, Output};

/// The settings every tiny config shares: the task, data, training and FQI sections.
macro_rules! tiny_sections {
    () => {
        r#"
[task]
horizon = 8

[data]
trajectories = 3
steps = 8
parallel = 4

[train]
iterations = 300

[fqi]
sampling_iters = 2
rollouts_per_iter = 2
fqi_iters = 2
"#
    };
}

/// A sparse config as people write one: every method on a task of 8 steps.
#[allow(dead_code)]
pub const TINY: &str = concat!(
    r#"
features = "pixels"
n_test = 2
parallel = 4
strips = 1
train_checkpoint_every = 50
methods = ["zero", "unweighted", "cem-unweighted", "fqi"]
"#,
    tiny_sections!(),
    r#"
[cem]
iterations = 3
rollouts_per_candidate = 1
"#
);

/// The stress test's tiny run: a shorter method list than [`TINY`]'s (no CEM), no strips.
#[allow(dead_code)]
pub const TINY_STRESS: &str = concat!(
    r#"
features = "pixels"
n_test = 2
parallel = 4
strips = 0
methods = ["zero", "unweighted", "fqi"]
"#,
    tiny_sections!()
);

/// Mesa's software drivers want a private runtime directory: give `c` one (named `name` in
/// the temporary directory) unless the environment has one.
#[allow(dead_code)]
pub fn private_runtime_dir(c: &mut Command, name: &str) {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let rt = std::env::temp_dir().join(name);
        std::fs::create_dir_all(&rt).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&rt, std::fs::Permissions::from_mode(0o700)).unwrap();
        c.env("XDG_RUNTIME_DIR", rt);
    }
}

/// Fail with `what` and the binary's stderr unless it succeeded.
#[allow(dead_code)]
pub fn check_ok(what: &str, o: &Output) {
    assert!(
        o.status.success(),
        "{what} failed ({}):\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
}
