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
