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
