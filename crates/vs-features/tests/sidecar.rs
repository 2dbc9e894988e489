//! The torch sidecar against `vservo.features` called directly, and its errors.
//!
//! These tests need the project venv with torch, so they are `#[ignore]`d in a plain
//! `cargo test` and named `needs_torch_*`: the README's test command builds the venv, exports
//! VSERVO_PYTHON and runs them with `--include-ignored` (with `--skip needs_torch_` where the
//! venv has no torch tier).

use std::path::{Path, PathBuf};
use std::process::Command;

use vs_dynamics::extractor::FeatureExtractor;
use vs_features::{FeatureError, SidecarOptions, TorchSidecar};

use vs_testkit::python;

/// Deterministic test images: smooth gradients plus a pseudo-random texture.
fn images(n: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|k| {
            let mut s = 0x9E37_79B9u32.wrapping_mul(k as u32 + 1);
            (0..128 * 128 * 3)
                .map(|i| {
                    s ^= s << 13;
                    s ^= s >> 17;
                    s ^= s << 5;
                    let (y, x, c) = (i / 384, (i / 3) % 128, i % 3);
                    ((x * (c + 1) + y * 2 + k * 40) as u32 % 200 + (s % 56)) as u8
                })
                .collect()
        })
        .collect()
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_sidecar_features_equal_direct_python_features() {
    let py = python();
    let imgs = images(5);
    let spec = "efficientnet-lite0:block3";
    let opts = SidecarOptions {
        python: Some(py.clone()),
        threads: Some(2),
    };
    let mut sc = TorchSidecar::start(spec, None, &opts).expect("sidecar starts");
    assert_eq!(sc.kind(), spec);
    assert_eq!(sc.channels(), 40);
    assert!(!sc.fingerprint().is_empty());
    let refs: Vec<&[u8]> = imgs.iter().map(|v| v.as_slice()).collect();
    // Two calls of different batch sizes on one session.
    let a = sc.extract_vec(&refs[..2], 128, 128).unwrap();
    let b = sc.extract_vec(&refs[2..], 128, 128).unwrap();
    let got: Vec<f32> = a.iter().chain(&b).flat_map(|m| m.data.clone()).collect();

    let dir = std::env::temp_dir().join(format!("vs-features-sidecar-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let raw = dir.join("images.u8");
    std::fs::write(&raw, imgs.concat()).unwrap();
    let out = dir.join("features.f32");
    let code = format!(
        "import numpy as np; from vservo.features import open_extractor; \
         x = np.fromfile({raw:?}, dtype=np.uint8).reshape(-1, 128, 128, 3); \
         open_extractor({spec:?})(x).astype('<f4').tofile({out:?})",
        raw = raw.display().to_string(),
        out = out.display().to_string()
    );
    let st = Command::new(&py).args(["-c", &code]).status().unwrap();
    assert!(st.success());
    let want: Vec<f32> = std::fs::read(&out)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(want.len(), got.len());
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = want
        .iter()
        .zip(&got)
        .map(|(w, g)| (w - g).abs())
        .fold(0f32, f32::max);
    assert!(
        worst <= 1e-5 * scale.max(1.0),
        "max |diff| {worst} (scale {scale})"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Options that run `python` with torch's default threads.
fn with_python(python: impl Into<PathBuf>) -> SidecarOptions {
    SidecarOptions {
        python: Some(python.into()),
        threads: None,
    }
}

/// The error of a sidecar start (no weights file) that must fail; `expect` says why it should.
fn start_error(spec: &str, opts: &SidecarOptions, expect: &str) -> FeatureError {
    TorchSidecar::start(spec, None, opts).err().expect(expect)
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_sidecar_errors_say_what_to_do() {
    let opts = with_python(python());
    // A layer the package does not offer: the Python side's message, with the choices.
    let e = start_error("efficientnet-lite0:block9", &opts, "unknown layer fails");
    assert!(matches!(e, FeatureError::Startup { .. }), "{e}");
    assert!(e.to_string().contains("block7"), "{e}");
    // VGG16 without its weights file names the file.
    let e = TorchSidecar::start(
        "vgg16:conv4_3",
        Some(Path::new("/nonexistent/vgg16-397923af.pth")),
        &opts,
    )
    .err()
    .expect("missing weights fail");
    assert!(
        e.to_string().contains("/nonexistent/vgg16-397923af.pth"),
        "{e}"
    );
    // No such interpreter: the hint says how to install the Python side.
    let bad = with_python("/nonexistent/python");
    let e = start_error("efficientnet-lite0:block1", &bad, "missing python fails");
    assert!(matches!(e, FeatureError::NoPython { .. }), "{e}");
    assert!(e.to_string().contains("setup-python.sh"), "{e}");
    // A Python without vservo (the interpreter with the venv's site-packages hidden).
    let sh = with_python("/bin/sh");
    let e = start_error("efficientnet-lite0:block1", &sh, "a non-Python fails");
    assert!(matches!(e, FeatureError::Startup { .. }), "{e}");
    // Bad batch input is an error before anything is sent.
    let mut sc = TorchSidecar::start("efficientnet-lite0:block1", None, &opts).unwrap();
    let img = vec![0u8; 10];
    assert!(sc.extract_vec(&[&img], 128, 128).is_err());
    let ok = vec![0u8; 128 * 128 * 3];
    assert_eq!(sc.extract_vec(&[&ok], 128, 128).unwrap()[0].channels, 16);
}
