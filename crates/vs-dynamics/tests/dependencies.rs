//! vs-dynamics is what an onboard controller embeds: its dependency tree must hold no
//! simulator, renderer, physics engine, Python or torch (SPEC section 4, CONVENTIONS).

#[test]
fn dependency_tree_has_no_simulator_renderer_or_python() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    let out = std::process::Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--manifest-path",
            manifest,
            "-p",
            "vs-dynamics",
            "-e",
            "normal,build",
            "--prefix",
            "none",
        ])
        .output()
        .expect("run cargo tree");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tree = String::from_utf8_lossy(&out.stdout);
    assert!(
        tree.lines()
            .next()
            .is_some_and(|l| l.starts_with("vs-dynamics")),
        "unexpected output:\n{tree}"
    );
    let forbidden = [
        "wgpu", "rapier", "pyo3", "numpy", "tch", "torch", "vs-sim", "vs-fqi", "vs-py", "winit",
    ];
    for line in tree.lines() {
        let name = line.split_whitespace().next().unwrap_or("");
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
/// on the lock of the build running this test nor rebuilds from scratch on every run.
#[test]
fn lean_build_has_no_training_progress_bars_or_thread_pool() {
    let cargo = env!("CARGO");
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let workspace = format!("{root}/Cargo.toml");
    let build = std::process::Command::new(cargo)
        .args([
            "build",
            "--offline",
            "--release",
            "--manifest-path",
            &workspace,
            "-p",
            "vs-dynamics",
            "--no-default-features",
            "--lib",
        ])
        .env("CARGO_TARGET_DIR", format!("{root}/target/lean"))
        .output()
        .expect("run cargo build");
    assert!(
        build.status.success(),
        "the lean build (cargo build -p vs-dynamics --no-default-features --lib) failed:\n{}",
        String::from_utf8_lossy(&build.stderr)
    );

    let out = std::process::Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--manifest-path",
            &workspace,
            "-p",
            "vs-dynamics",
            "--no-default-features",
            "-e",
            "normal",
            "--prefix",
            "none",
        ])
        .output()
        .expect("run cargo tree");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tree = String::from_utf8_lossy(&out.stdout);
    let names: Vec<&str> = tree
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert_eq!(
        names.first(),
        Some(&"vs-dynamics"),
        "unexpected output:\n{tree}"
    );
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
            !names.contains(&name),
            "the lean vs-dynamics build depends on {name}:\n{tree}"
        );
    }
    // The loader and the servo stay in.
    for name in ["safetensors", "nalgebra", "serde_json"] {
        assert!(names.contains(&name), "lean tree lacks {name}:\n{tree}");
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
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let out = std::process::Command::new(env!("CARGO"))
        .args([
            "run",
            "--offline",
            "--release",
            "--quiet",
            "--manifest-path",
            &format!("{root}/Cargo.toml"),
            "-p",
            "vs-dynamics",
            "--no-default-features",
            "--example",
            "lean_servo",
            "--",
        ])
        .args([&model_path, &theta_path, &feats_path])
        .env("CARGO_TARGET_DIR", format!("{root}/target/lean"))
        .output()
        .expect("run cargo run --example lean_servo");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success(),
        "the lean servo example failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect();
    assert_eq!(got, expected, "lean build vs full build actions");
    assert!(
        expected.iter().any(|a| a != "[0.0, 0.0, 0.0, 0.0]"),
        "a servo that always outputs 0 would pass: {expected:?}"
    );
}
