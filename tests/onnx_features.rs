//! The native ONNX feature runtime (issue 10): an export of `python -m vservo.export`, run by
//! both backends of vs-features, against torch on frames rendered by the simulator; the
//! loader's errors; `fqi --features onnx:FILE` with no Python.
//!
//! These tests need the project venv with torch (the export and the torch reference), so they
//! are `#[ignore]`d in a plain `cargo test` and named `needs_torch_*`: the test command exports
//! VSERVO_PYTHON and runs them with `--include-ignored` (with `--skip needs_torch_` where the
//! venv has no torch tier).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{exports, max_rel_diff, python, rendered_frames, torch_features, SPEC};
use vs_dynamics::bilinear::{BilinearDynamics, Variant};
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::Standardizer;
use vs_dynamics::model::ModelFile;
use vs_features::{check_model, Backend, FeatureError, FeatureSpec, OnnxFeatures, OnnxOptions};

fn options(backend: Backend) -> OnnxOptions {
    OnnxOptions {
        backend: Some(backend),
        threads: Some(2),
        ort_library: None,
    }
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_onnx_features_equal_torch_on_rendered_frames() {
    let py = python();
    let ex = exports(&py);
    let frames = rendered_frames();
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let want = torch_features(&py, &frames, &ex.dir);
    for path in [&ex.nhwc, &ex.nchw] {
        for backend in Backend::available() {
            let mut f = OnnxFeatures::open(path, &options(backend))
                .unwrap_or_else(|e| panic!("{backend:?} opens {}: {e}", path.display()));
            assert_eq!(f.kind(), SPEC);
            assert_eq!(f.channels(), 40);
            assert_eq!(f.backend(), backend);
            // One batch, and frame by frame: both equal torch's features.
            let batch = f.extract_vec(&refs, 128, 128).unwrap();
            let got: Vec<f32> = batch.iter().flat_map(|m| m.data.clone()).collect();
            let rel = max_rel_diff(&got, &want);
            eprintln!(
                "{} on {backend:?}: max |diff| / scale = {rel:.2e} over {} frames",
                path.display(),
                frames.len()
            );
            assert!(
                rel <= 1e-4,
                "{backend:?} {}: relative {rel}",
                path.display()
            );
            for (i, r) in refs.iter().enumerate().take(3) {
                let one = f.extract_vec(&[r], 128, 128).unwrap();
                assert_eq!(one[0].shape(), (40, 32, 32));
                let plane = 40 * 32 * 32;
                let rel = max_rel_diff(&one[0].data, &want[i * plane..(i + 1) * plane]);
                assert!(rel <= 1e-4, "frame {i}: relative {rel}");
            }
            // Wrong image sizes are errors, not panics.
            assert!(f.extract_vec(&[&frames[0][..100]], 128, 128).is_err());
            assert!(f.map_size(64, 64).is_err());
        }
    }
    // The spec the pipeline parses records the torch extractor's kind and fingerprint, so a
    // model trained on sidecar features is usable with the ONNX runtime and vice versa.
    let spec = FeatureSpec::parse(&format!("onnx:{}", ex.nhwc.display()), None).unwrap();
    assert_eq!(spec.kind(), SPEC);
    assert_eq!(
        spec.kind(),
        FeatureSpec::parse(SPEC, None).unwrap().kind(),
        "onnx and torch specs of one extractor share the kind"
    );
    let opened = vs_features::open(&spec, &Default::default()).unwrap();
    assert_eq!(opened.kind(), SPEC);
    // The fingerprint names the torch extractor's weights (the sidecar's digest) and this
    // runtime, so cached features of the two stay apart while models are interchangeable.
    let sidecar = vs_features::TorchSidecar::start(
        SPEC,
        None,
        &vs_features::SidecarOptions {
            python: Some(py.clone()),
            threads: Some(2),
        },
    )
    .unwrap();
    assert_eq!(sidecar.kind(), opened.kind());
    let weights = sidecar.fingerprint();
    let weights = weights.split('+').next().unwrap();
    assert!(!weights.is_empty());
    assert_eq!(opened.fingerprint(), format!("{weights}+onnx"));
    assert!(FeatureSpec::parse(&format!("onnx:{}", ex.nhwc.display()), Some("w".into())).is_err());
}

/// The resolution modes (issue 21) exported to ONNX and run here equal the independent torch
/// reference (python/tests/reference.py: EfficientNet-Lite0 in functional ops from the state
/// dict, F.interpolate for the resize) on rendered frames, to 1e-5 relative.
#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_onnx_resolution_modes_equal_the_torch_reference() {
    let py = python();
    let dir = exports(&py).dir.join("modes");
    std::fs::create_dir_all(&dir).unwrap();
    let frames = rendered_frames();
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let raw = dir.join("frames.u8");
    std::fs::write(&raw, frames.concat()).unwrap();
    let reference = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/tests/reference.py");
    let modes = [
        ("efficientnet-lite0:block7@native", 4, 320),
        ("efficientnet-lite0:block5@os8-32", 32, 112),
    ];
    let onnx_of = |spec: &str| dir.join(format!("{}.onnx", spec.replace([':', '@'], "-")));
    let jobs: Vec<(&str, PathBuf, &str)> = modes
        .iter()
        .map(|(spec, ..)| (*spec, onnx_of(spec), "nhwc-uint8"))
        .collect();
    common::export_all(&py, &jobs);
    for (spec, side, channels) in modes {
        let onnx = onnx_of(spec);
        let out = onnx.with_extension("f32");
        let st = Command::new(&py)
            .arg(&reference)
            .args([spec])
            .arg(&raw)
            .arg(&out)
            .status()
            .unwrap();
        assert!(st.success(), "reference features of {spec}");
        let want: Vec<f32> = std::fs::read(&out)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        for backend in Backend::available() {
            let mut f = OnnxFeatures::open(&onnx, &options(backend)).unwrap();
            assert_eq!(f.kind(), spec);
            assert_eq!(f.map_size(128, 128).unwrap(), (side, side), "{spec}");
            let got = f.extract_vec(&refs, 128, 128).unwrap();
            assert!(got.iter().all(|m| m.shape() == (channels, side, side)));
            let got: Vec<f32> = got.iter().flat_map(|m| m.data.clone()).collect();
            let rel = max_rel_diff(&got, &want);
            eprintln!("{spec} on {backend:?}: max |diff| / scale = {rel:.2e}");
            assert!(rel <= 1e-5, "{spec} on {backend:?}: relative {rel}");
        }
    }
}

fn model_of(kind: &str, channels: usize) -> ModelFile {
    model_at(kind, channels, 32)
}

/// A model whose pyramid starts at `base` x `base` (three levels).
fn model_at(kind: &str, channels: usize, base: usize) -> ModelFile {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let dynamics = BilinearDynamics::glorot(
        channels,
        &[(base, base), (base / 2, base / 2), (base / 4, base / 4)],
        Variant::LocallyConnected,
        3,
        &mut rng,
    )
    .unwrap();
    ModelFile {
        feature_kind: kind.into(),
        dynamics,
        standardizer: Some(Standardizer::identity(channels)),
    }
}

/// A copy of the nhwc export in its own directory, with `edit` applied to the sidecar JSON and
/// `onnx` as the graph bytes (the sidecar's size and digest then updated to match them when
/// `fix_digest`).
fn variant(
    ex: &Path,
    dir: &Path,
    name: &str,
    onnx: &[u8],
    fix_digest: bool,
    edit: impl FnOnce(&mut serde_json::Value),
) -> PathBuf {
    use sha2::Digest;
    let d = dir.join(name);
    std::fs::create_dir_all(&d).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ex.with_extension("json")).unwrap()).unwrap();
    if fix_digest {
        meta["onnx"]["bytes"] = onnx.len().into();
        let digest: String = sha2::Sha256::digest(onnx)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        meta["onnx"]["sha256"] = digest.into();
    }
    edit(&mut meta);
    let p = d.join("features.onnx");
    std::fs::write(&p, onnx).unwrap();
    std::fs::write(p.with_extension("json"), meta.to_string()).unwrap();
    p
}

fn open_err(path: &Path, backend: Backend) -> String {
    match OnnxFeatures::open(path, &options(backend)) {
        Ok(_) => panic!("{} opened with {backend:?}", path.display()),
        Err(e) => {
            assert!(matches!(e, FeatureError::Onnx { .. }), "{e}");
            let s = e.to_string();
            assert!(
                s.contains(&path.display().to_string()),
                "names the file: {s}"
            );
            s
        }
    }
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_bad_onnx_files_are_clear_errors_and_model_mismatches_are_caught_at_load() {
    let py = python();
    let ex = exports(&py);
    let dir = ex.dir.join("bad");
    let good = std::fs::read(&ex.nhwc).unwrap();
    let nchw = std::fs::read(&ex.nchw).unwrap();
    for backend in Backend::available() {
        // Missing ONNX file, sidecar present.
        let p = variant(&ex.nhwc, &dir, "missing", &good, false, |_| {});
        std::fs::remove_file(&p).unwrap();
        let e = open_err(&p, backend);
        assert!(e.contains("cannot open"), "{e}");
        // Missing sidecar.
        let p = variant(&ex.nhwc, &dir, "nosidecar", &good, false, |_| {});
        std::fs::remove_file(p.with_extension("json")).unwrap();
        let e = open_err(&p, backend);
        assert!(
            e.contains("JSON sidecar") && e.contains("vservo.export"),
            "{e}"
        );
        // Truncated: caught by the size the sidecar recorded, before parsing.
        let p = variant(
            &ex.nhwc,
            &dir,
            "truncated",
            &good[..good.len() / 2],
            false,
            |_| {},
        );
        let e = open_err(&p, backend);
        assert!(e.contains("truncated"), "{e}");
        // Same size, other bytes: the digest.
        let mut flipped = good.clone();
        let k = flipped.len() / 2;
        flipped[k] ^= 0xff;
        let p = variant(&ex.nhwc, &dir, "flipped", &flipped, false, |_| {});
        let e = open_err(&p, backend);
        assert!(e.contains("SHA-256"), "{e}");
        // Not a graph at all, with a sidecar that matches it: the backend's parse error.
        let p = variant(&ex.nhwc, &dir, "garbage", &[7u8; 4096], true, |_| {});
        let e = open_err(&p, backend);
        assert!(e.contains("cannot"), "{e}");
        // A half graph whose sidecar matches it: still an error, not a panic.
        let p = variant(
            &ex.nhwc,
            &dir,
            "half",
            &good[..good.len() / 2],
            true,
            |_| {},
        );
        open_err(&p, backend);
        // Wrong input shape: the planar-float graph under a uint8 NHWC sidecar.
        let p = variant(&ex.nhwc, &dir, "wrong-input", &nchw, true, |_| {});
        let e = open_err(&p, backend);
        assert!(e.contains("the graph's input"), "{e}");
        // Wrong channel count: the sidecar claims 24 channels for a 40-channel graph.
        let p = variant(&ex.nhwc, &dir, "wrong-channels", &good, true, |m| {
            m["channels"] = 24.into();
            m["output"]["shape"] = serde_json::json!(["N", 24, 32, 32]);
        });
        let e = open_err(&p, backend);
        assert!(e.contains("the graph's output"), "{e}");
        // A sidecar that disagrees with itself, and one of another format.
        let p = variant(&ex.nhwc, &dir, "inconsistent", &good, true, |m| {
            m["channels"] = 24.into();
        });
        let e = open_err(&p, backend);
        assert!(e.contains("disagrees"), "{e}");
        let p = variant(&ex.nhwc, &dir, "format", &good, true, |m| {
            m["format"] = "something-else/9".into();
        });
        let e = open_err(&p, backend);
        assert!(e.contains("format"), "{e}");
    }
    assert!(FeatureSpec::parse("onnx:/nonexistent/f.onnx", None).is_err());
    assert!(FeatureSpec::parse("onnx:", None).is_err());

    // check_model: kind and channels against a dynamics model, before any frame.
    let f = OnnxFeatures::open(&ex.nhwc, &OnnxOptions::default()).unwrap();
    let path = Path::new("model.safetensors");
    let image = (128, 128);
    check_model(&f, &model_of(SPEC, 40), path, image).expect("matching model");
    let e = check_model(&f, &model_of("pixels", 3), path, image).unwrap_err();
    assert!(matches!(e, FeatureError::ModelMismatch { .. }), "{e}");
    let s = e.to_string();
    assert!(
        s.contains("\"pixels\"") && s.contains("3 channels") && s.contains("40"),
        "{s}"
    );
    let e = check_model(
        &f,
        &model_of("efficientnet-lite0:block3@upsample", 40),
        path,
        image,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("other features"), "{e}");
    // A model of another resolution (a 16x16 pyramid base: block3@native) refuses these 32x32
    // maps at load time, naming both sizes and both kinds.
    let e = check_model(
        &f,
        &model_at("efficientnet-lite0:block3@native", 40, 16),
        path,
        image,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("16x16") && e.contains("32x32") && e.contains("@native") && e.contains(SPEC),
        "{e}"
    );
    let mut m = model_of(SPEC, 40);
    m.standardizer = None;
    assert!(check_model(&f, &m, path, image).is_err());
}

/// The `fqi` binary beside this test binary (cargo builds it for the workspace's tests).
fn fqi_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let p = dir.join(format!("fqi{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "{} not built: run the workspace's tests (cargo test --workspace), or cargo build \
         --bin fqi with the same profile",
        p.display()
    );
    p
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_fqi_pipeline_runs_on_onnx_features_with_no_python() {
    let py = python();
    let ex = exports(&py);
    let out = ex.dir.join("fqi-run");
    std::fs::create_dir_all(&out).unwrap();
    let config = out.join("tiny.toml");
    std::fs::write(
        &config,
        "strips = 0\n[data]\ntrajectories = 4\nsteps = 8\n[task]\nhorizon = 12\n",
    )
    .unwrap();
    // No Python reachable: a bogus VSERVO_PYTHON and a PATH without interpreters. ONNX
    // Runtime's library (what the onnxruntime wheel ships) is given by path, as on a robot.
    let ort = vs_features::find_onnxruntime().expect("ONNX Runtime's library in the venv");
    let st = Command::new(fqi_binary())
        .args(["--features", &format!("onnx:{}", ex.nhwc.display())])
        .args([
            "--methods",
            "zero,unweighted",
            "--n-test",
            "2",
            "--train-iters",
            "30",
        ])
        .args(["--parallel", "2", "--quiet", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(out.join("run"))
        .arg("--cache")
        .arg(out.join("cache"))
        .env("VSERVO_PYTHON", "/nonexistent/python")
        .env("ORT_DYLIB_PATH", &ort)
        .env("PATH", "/nonexistent")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&st.stderr);
    assert!(st.status.success(), "fqi failed:\n{log}");
    let res: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run/results.json")).unwrap())
            .unwrap();
    assert_eq!(
        res["config"]["features"], SPEC,
        "the recorded kind is the extractor's"
    );
    assert_eq!(res["results"].as_array().map(|a| a.len()), Some(2));
    let cfg = std::fs::read_to_string(out.join("run/config.toml")).unwrap();
    assert!(cfg.contains(SPEC), "{cfg}");
}
