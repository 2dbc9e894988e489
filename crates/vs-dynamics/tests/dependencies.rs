//! vs-dynamics is what an onboard controller embeds: its dependency tree must hold no
//! simulator, renderer, physics engine, Python or torch (SPEC section 4, CONVENTIONS).

use std::ffi::OsStr;

/// The workspace root.
const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// Run `cargo <args> --offline --manifest-path <workspace>` (in the lean build's own target
/// directory, target/lean, when `lean`) and return its stdout; a failure fails the test with
/// cargo's stderr.
fn cargo<I: AsRef<OsStr>>(args: impl IntoIterator<Item = I>, lean: bool) -> String {
    let mut cmd = std::process::Command::new(env!("CARGO"));
    let mut args: Vec<std::ffi::OsString> = args.into_iter().map(|a| a.as_ref().into()).collect();
    let what = args
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join(" ");
    args.splice(
        1..1,
        [
            "--offline".into(),
            "--manifest-path".into(),
            format!("{ROOT}/Cargo.toml").into(),
        ],
    );
    cmd.args(args);
    if lean {
        cmd.env("CARGO_TARGET_DIR", format!("{ROOT}/target/lean"));
    }
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("run cargo {what}: {e}"));
    assert!(
        out.status.success(),
        "cargo {what} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The crate names in vs-dynamics' dependency tree (itself first) along `edges`, with the
/// features `features` (e.g. `--no-default-features`).
fn tree_names(features: &[&str], edges: &str) -> Vec<String> {
    let mut args = vec!["tree", "-p", "vs-dynamics"];
    args.extend(features);
    args.extend(["-e", edges, "--prefix", "none"]);
    let tree = cargo(args, false);
    let names: Vec<String> = tree
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_string)
        .collect();
    assert_eq!(
        names.first().map(String::as_str),
        Some("vs-dynamics"),
        "unexpected output:\n{tree}"
    );
    names
}

#[test]
fn dependency_tree_has_no_simulator_renderer_or_python() {
    let forbidden = [
        "wgpu", "rapier", "pyo3", "numpy", "tch", "torch", "vs-sim", "vs-fqi", "vs-py", "winit",
    ];
    for name in tree_names(&[], "normal,build") {
        for f in forbidden {
            assert!(
                !(name == f
                    || name.starts_with(&format!("{f}-"))
                    || name.starts_with(&format!("{f}_"))),
                "vs-dynamics depends on {name}"
            );
        }
    }
}

/// The lean servo build (`default-features = false`, issue 10): the servo, the model loader and
/// the features build alone, and the tree holds no thread pool, progress bars or training
/// dependencies. It builds into its own target directory (target/lean) so that it neither waits
/// on the lock of the build running this test nor rebuilds from scratch on every run, and with
/// the workspace's `lean` profile (unoptimised: it compiles in 60% of a release build's CPU
/// time, and optimisation changes no float result, so the bitwise comparison below holds).
#[test]
fn lean_build_has_no_training_progress_bars_or_thread_pool() {
    let lean = ["-p", "vs-dynamics", "--no-default-features"];
    cargo(
        ["build", "--profile", "lean", "--lib"].iter().chain(&lean),
        true,
    );
    let names = tree_names(&["--no-default-features"], "normal");
    // The thread pool, the progress bars, and what only training needs (dense linear algebra,
    // random initialisation and sampling, f16 feature sets).
    let absent = [
        "rayon",
        "rayon-core",
        "indicatif",
        "faer",
        "rand",
        "rand_chacha",
        "rand_distr",
        "half",
    ];
    for name in absent {
        assert!(
            !names.iter().any(|n| n == name),
            "the lean vs-dynamics build depends on {name}: {names:?}"
        );
    }
    // The loader and the servo stay in.
    for name in ["safetensors", "nalgebra", "serde_json"] {
        assert!(
            names.iter().any(|n| n == name),
            "lean tree lacks {name}: {names:?}"
        );
    }
}

/// A deterministic pseudo-random value in [-scale, scale) (splitmix64).
fn noise(state: &mut u64, scale: f32) -> f32 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    scale * (2.0 * (z >> 40) as f32 / (1u64 << 24) as f32 - 1.0)
}

#[test]
fn lean_servo_gives_bitwise_the_full_builds_actions() {
    use vs_dynamics::{
        BilinearDynamics, BoxMode, FeatureMaps, FeaturePyramid, ModelFile, ServoPolicy,
        Standardizer, Theta, Variant,
    };
    // 16 channels: over the size at which the full build runs the servo on rayon's pool, so
    // the threaded path of this build is compared with the lean build's sequential one.
    let (channels, sizes) = (16, [(32, 32), (16, 16), (8, 8)]);
    let mut state = 7u64;
    let mut dynamics =
        BilinearDynamics::zeros(channels, &sizes, Variant::LocallyConnected, 5).unwrap();
    for lvl in &mut dynamics.levels {
        lvl.w.iter_mut().for_each(|w| *w = noise(&mut state, 0.05));
        lvl.b.iter_mut().for_each(|b| *b = noise(&mut state, 0.05));
    }
    let frame = |state: &mut u64| {
        let data = (0..channels * 32 * 32)
            .map(|_| 3.0 + noise(state, 2.0))
            .collect();
        FeatureMaps::new(channels, 32, 32, data).unwrap()
    };
    let frames: Vec<FeatureMaps> = (0..4).map(|_| frame(&mut state)).collect();
    let standardizer = Standardizer::fit(frames.iter()).unwrap();
    let file = ModelFile {
        feature_kind: "test:16".into(),
        dynamics,
        standardizer: Some(standardizer.clone()),
    };
    let n_cl = file.dynamics.n_cl();
    let theta = Theta {
        w: (0..n_cl)
            .map(|_| 0.5 + noise(&mut state, 0.5) as f64)
            .collect(),
        lambda: [0.01, 0.02, 0.03, 0.04],
    };

    let dir = std::env::temp_dir().join(format!("vservo-lean-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (model_path, theta_path, feats_path) = (
        dir.join("model.safetensors"),
        dir.join("theta.json"),
        dir.join("features.f32"),
    );
    file.save(&model_path).unwrap();
    theta.save(&theta_path).unwrap();
    let bytes: Vec<u8> = frames
        .iter()
        .flat_map(|m| m.data.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    std::fs::write(&feats_path, bytes).unwrap();

    // This (full) build's actions.
    let mut servo = ServoPolicy::from_model_file(&file, theta, BoxMode::Clip).unwrap();
    let pyramid = |m: &FeatureMaps| FeaturePyramid::build(m, &standardizer, 3).unwrap();
    servo.set_goal(&pyramid(&frames[0])).unwrap();
    let expected: Vec<String> = frames[1..]
        .iter()
        .map(|m| format!("{:?}", servo.act(&pyramid(m)).unwrap()))
        .collect();

    // The lean build's, from the files.
    let out = cargo(
        [
            OsStr::new("run"),
            OsStr::new("--profile"),
            OsStr::new("lean"),
            OsStr::new("--quiet"),
            OsStr::new("-p"),
            OsStr::new("vs-dynamics"),
            OsStr::new("--no-default-features"),
            OsStr::new("--example"),
            OsStr::new("lean_servo"),
            OsStr::new("--"),
            model_path.as_os_str(),
            theta_path.as_os_str(),
            feats_path.as_os_str(),
        ],
        true,
    );
    let _ = std::fs::remove_dir_all(&dir);
    let got: Vec<String> = out.lines().map(str::to_string).collect();
    assert_eq!(got, expected, "lean build vs full build actions");
    assert!(
        expected.iter().any(|a| a != "[0.0, 0.0, 0.0, 0.0]"),
        "a servo that always outputs 0 would pass: {expected:?}"
    );
}
