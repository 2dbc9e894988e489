//! Fuzzing of the ONNX feature loader (issue 11): [`OnnxFeatures::open`] (with the tract
//! backend, which needs nothing installed, and with ONNX Runtime too when its library is
//! found, as in the project venv), [`OnnxMeta::load`] and `FeatureSpec::parse`
//! (`onnx:FILE`), on a small export (`FILE.onnx` + `FILE.json`) built here, with no Python:
//! the ONNX protobuf is encoded by hand (an NHWC uint8 graph Cast -> Transpose -> AveragePool
//! -> Conv with initializers, and an NCHW float graph AveragePool -> Relu, 32x32 frames to
//! 16x16 maps), the sidecar is what `python -m vservo.export` writes.
//!
//! The promise checked: every input gives an error that names the file, or an extractor that
//! is usable (it extracts a frame into maps of the sidecar's shape, or errs) — never a panic.
//! Inputs:
//!
//! * mutated sidecars (byte edits, truncation; structured edits: any node replaced by another
//!   JSON value, keys dropped, arrays grown or cut) with the valid model: a truncated sidecar
//!   is always an error;
//! * model bytes truncated, bit-flipped or overwritten, with the sidecar as exported (always
//!   an error: its size and SHA-256 no longer match; a truncated model is always an error)
//!   and with a sidecar re-recording their size and digest (what a re-export of a corrupt
//!   graph looks like: the protobuf reaches tract);
//! * graphs changed structurally before encoding (op types, attributes, shapes, element
//!   types, dangling or renamed edges, initializer dims and data, opset and IR versions),
//!   with a matching digest.
//!
//! Each open parses and optimizes a tiny graph (a few milliseconds), so the default stays
//! 300 generated cases per test (`VSERVO_FUZZ_CASES`), about 5 s in all; a long run:
//! `VSERVO_FUZZ_CASES=20000 cargo test --release -p vs-features --test fuzz_onnx -- --nocapture`.
//! `VSERVO_FUZZ_SEED` picks another deterministic seed. Each test prints how many inputs it
//! fed to the loader.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;
use serde_json::Value;
use sha2::{Digest, Sha256};
use vs_dynamics::extractor::FeatureExtractor;
use vs_features::{Backend, FeatureSpec, OnnxFeatures, OnnxMeta, OnnxOptions};
use vs_testkit::{bytes, fuzz_cases as cases, fuzz_runner as runner, json, no_panic};

// ---------------------------------------------------------------------------------------------
// Harness (vs-testkit)

fn options(backend: Backend) -> OnnxOptions {
    OnnxOptions {
        backend: Some(backend),
        threads: Some(1),
        ort_library: None,
    }
}

/// The backends to fuzz: tract when compiled in (the `tract` feature), and ONNX Runtime
/// when its library is found (the venv's, through VSERVO_PYTHON, or ORT_DYLIB_PATH).
/// Without tract the tests are ignored unless asked for (`--include-ignored`), and then ONNX
/// Runtime must be found.
fn backends() -> Vec<Backend> {
    let mut b = Vec::new();
    if Backend::Tract.compiled() {
        b.push(Backend::Tract);
    }
    if Backend::Ort.compiled() && vs_features::find_onnxruntime().is_some() {
        b.push(Backend::Ort);
    } else {
        eprintln!("fuzz_onnx: ONNX Runtime not found, fuzzing the tract backend only");
    }
    assert!(
        !b.is_empty(),
        "no ONNX backend to fuzz: build with `--features tract`, or set VSERVO_PYTHON to the \
         project venv's python (its onnxruntime) or ORT_DYLIB_PATH"
    );
    b
}

/// The first backend to fuzz (for the checks that run on one).
fn first_backend() -> Backend {
    backends()[0]
}

/// "tract 12, ort 10": inputs opened per backend.
/// A fuzz target's tally over every backend: the inputs tried, and how many each opened.
struct Tally {
    backends: Vec<Backend>,
    tried: AtomicUsize,
    opened: Vec<AtomicUsize>,
}

impl Tally {
    fn new() -> Self {
        let backends = backends();
        let opened = backends.iter().map(|_| AtomicUsize::new(0)).collect();
        Self {
            backends,
            tried: AtomicUsize::new(0),
            opened,
        }
    }

    /// [`check_open`] `path` with every backend; `check` sees whether each opened it.
    fn open_each(
        &self,
        path: &Path,
        truncated: bool,
        what: &str,
        mut check: impl FnMut(bool) -> Result<(), TestCaseError>,
    ) -> Result<(), TestCaseError> {
        for (b, n) in self.backends.iter().zip(&self.opened) {
            self.tried.fetch_add(1, Ordering::Relaxed);
            let ok = check_open(path, truncated, what, *b)?;
            check(ok)?;
            if ok {
                n.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    /// Print the tally of the fuzz target `target` and remove its scratch `dir`.
    fn report(&self, target: &str, dir: &Path) {
        let opened = self
            .backends
            .iter()
            .zip(&self.opened)
            .map(|(b, n)| format!("{} {}", b.name(), n.load(Ordering::Relaxed)))
            .collect::<Vec<_>>()
            .join(", ");
        eprintln!(
            "fuzz OnnxFeatures::open ({target}): {} inputs tried ({} generated cases; opened: \
             {opened})",
            self.tried.load(Ordering::Relaxed),
            cases(),
        );
        std::fs::remove_dir_all(dir).ok();
    }
}

// ---------------------------------------------------------------------------------------------
// ONNX protobuf, encoded by hand (onnx.proto3 field numbers)

fn varint(out: &mut Vec<u8>, mut v: u64) {
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return;
        }
        out.push(b | 0x80);
    }
}

fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
    varint(out, (u64::from(field) << 3) | u64::from(wire));
}

fn int_field(out: &mut Vec<u8>, field: u32, v: i64) {
    key(out, field, 0);
    varint(out, v as u64);
}

fn bytes_field(out: &mut Vec<u8>, field: u32, b: &[u8]) {
    key(out, field, 2);
    varint(out, b.len() as u64);
    out.extend_from_slice(b);
}

fn str_field(out: &mut Vec<u8>, field: u32, s: &str) {
    bytes_field(out, field, s.as_bytes());
}

const FLOAT: i32 = 1;
const UINT8: i32 = 2;
const INT64: i32 = 7;

#[derive(Clone, Debug, PartialEq)]
enum Dim {
    Value(i64),
    Param(String),
}

#[derive(Clone, Debug)]
struct ValueInfo {
    name: String,
    elem: i32,
    dims: Option<Vec<Dim>>,
}

#[derive(Clone, Debug)]
enum AttrValue {
    Int(i64),
    Ints(Vec<i64>),
    Float(f32),
    Str(String),
}

#[derive(Clone, Debug)]
struct Attr {
    name: String,
    value: AttrValue,
}

#[derive(Clone, Debug)]
struct Node {
    op: String,
    inputs: Vec<String>,
    outputs: Vec<String>,
    attrs: Vec<Attr>,
}

#[derive(Clone, Debug)]
struct Init {
    name: String,
    dims: Vec<i64>,
    elem: i32,
    floats: Vec<f32>,
    /// Use `raw_data` (little-endian bytes) instead of `float_data`.
    raw: bool,
}

#[derive(Clone, Debug)]
struct Model {
    ir_version: i64,
    opset: i64,
    nodes: Vec<Node>,
    inits: Vec<Init>,
    inputs: Vec<ValueInfo>,
    outputs: Vec<ValueInfo>,
}

impl ValueInfo {
    fn encode(&self) -> Vec<u8> {
        let mut tensor = Vec::new();
        int_field(&mut tensor, 1, i64::from(self.elem));
        if let Some(dims) = &self.dims {
            let mut shape = Vec::new();
            for d in dims {
                let mut dim = Vec::new();
                match d {
                    Dim::Value(v) => int_field(&mut dim, 1, *v),
                    Dim::Param(p) => str_field(&mut dim, 2, p),
                }
                bytes_field(&mut shape, 1, &dim);
            }
            bytes_field(&mut tensor, 2, &shape);
        }
        let mut ty = Vec::new();
        bytes_field(&mut ty, 1, &tensor);
        let mut out = Vec::new();
        str_field(&mut out, 1, &self.name);
        bytes_field(&mut out, 2, &ty);
        out
    }
}

impl Attr {
    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        str_field(&mut out, 1, &self.name);
        match &self.value {
            AttrValue::Float(f) => {
                key(&mut out, 2, 5);
                out.extend_from_slice(&f.to_le_bytes());
                int_field(&mut out, 20, 1);
            }
            AttrValue::Int(i) => {
                int_field(&mut out, 3, *i);
                int_field(&mut out, 20, 2);
            }
            AttrValue::Str(s) => {
                str_field(&mut out, 4, s);
                int_field(&mut out, 20, 3);
            }
            AttrValue::Ints(v) => {
                let mut packed = Vec::new();
                for &i in v {
                    varint(&mut packed, i as u64);
                }
                bytes_field(&mut out, 8, &packed);
                int_field(&mut out, 20, 7);
            }
        }
        out
    }
}

impl Node {
    fn encode(&self, k: usize) -> Vec<u8> {
        let mut out = Vec::new();
        for i in &self.inputs {
            str_field(&mut out, 1, i);
        }
        for o in &self.outputs {
            str_field(&mut out, 2, o);
        }
        str_field(&mut out, 3, &format!("node{k}"));
        str_field(&mut out, 4, &self.op);
        for a in &self.attrs {
            bytes_field(&mut out, 5, &a.encode());
        }
        out
    }
}

impl Init {
    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let mut dims = Vec::new();
        for &d in &self.dims {
            varint(&mut dims, d as u64);
        }
        bytes_field(&mut out, 1, &dims);
        int_field(&mut out, 2, i64::from(self.elem));
        if self.raw {
            let raw: Vec<u8> = self.floats.iter().flat_map(|f| f.to_le_bytes()).collect();
            bytes_field(&mut out, 9, &raw);
        } else {
            let packed: Vec<u8> = self.floats.iter().flat_map(|f| f.to_le_bytes()).collect();
            bytes_field(&mut out, 4, &packed);
        }
        str_field(&mut out, 8, &self.name);
        out
    }
}

impl Model {
    fn encode(&self) -> Vec<u8> {
        let mut graph = Vec::new();
        for (k, n) in self.nodes.iter().enumerate() {
            bytes_field(&mut graph, 1, &n.encode(k));
        }
        str_field(&mut graph, 2, "fuzz");
        for i in &self.inits {
            bytes_field(&mut graph, 5, &i.encode());
        }
        for i in &self.inputs {
            bytes_field(&mut graph, 11, &i.encode());
        }
        for o in &self.outputs {
            bytes_field(&mut graph, 12, &o.encode());
        }
        let mut opset = Vec::new();
        str_field(&mut opset, 1, "");
        int_field(&mut opset, 2, self.opset);
        let mut out = Vec::new();
        int_field(&mut out, 1, self.ir_version);
        str_field(&mut out, 2, "vservo-fuzz");
        bytes_field(&mut out, 7, &graph);
        bytes_field(&mut out, 8, &opset);
        out
    }
}

fn node(op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<Attr>) -> Node {
    Node {
        op: op.into(),
        inputs: inputs.iter().map(|s| s.to_string()).collect(),
        outputs: outputs.iter().map(|s| s.to_string()).collect(),
        attrs,
    }
}

fn ints(name: &str, v: &[i64]) -> Attr {
    Attr {
        name: name.into(),
        value: AttrValue::Ints(v.to_vec()),
    }
}

fn int(name: &str, v: i64) -> Attr {
    Attr {
        name: name.into(),
        value: AttrValue::Int(v),
    }
}

fn io(name: &str, elem: i32, dims: &[i64]) -> ValueInfo {
    ValueInfo {
        name: name.into(),
        elem,
        dims: Some(
            std::iter::once(Dim::Param("N".into()))
                .chain(dims.iter().map(|&d| Dim::Value(d)))
                .collect(),
        ),
    }
}

/// uint8 (N, 32, 32, 3) -> float (N, 4, 16, 16): cast, to NCHW, 2x2 mean pool, 1x1 conv.
fn nhwc_model() -> Model {
    Model {
        ir_version: 8,
        opset: 13,
        nodes: vec![
            node(
                "Cast",
                &["images"],
                &["f"],
                vec![int("to", i64::from(FLOAT))],
            ),
            node(
                "Transpose",
                &["f"],
                &["nchw"],
                vec![ints("perm", &[0, 3, 1, 2])],
            ),
            node(
                "AveragePool",
                &["nchw"],
                &["pooled"],
                vec![ints("kernel_shape", &[2, 2]), ints("strides", &[2, 2])],
            ),
            node("Conv", &["pooled", "w", "b"], &["features"], vec![]),
        ],
        inits: vec![
            Init {
                name: "w".into(),
                dims: vec![4, 3, 1, 1],
                elem: FLOAT,
                floats: (0..12).map(|i| (i as f32 - 5.0) / 100.0).collect(),
                raw: true,
            },
            Init {
                name: "b".into(),
                dims: vec![4],
                elem: FLOAT,
                floats: vec![0.5, -0.5, 1.0, 0.0],
                raw: false,
            },
        ],
        inputs: vec![io("images", UINT8, &[32, 32, 3])],
        outputs: vec![io("features", FLOAT, &[4, 16, 16])],
    }
}

/// float (N, 3, 32, 32) -> float (N, 3, 16, 16): 2x2 mean pool, relu.
fn nchw_model() -> Model {
    Model {
        ir_version: 7,
        opset: 11,
        nodes: vec![
            node(
                "AveragePool",
                &["images"],
                &["pooled"],
                vec![ints("kernel_shape", &[2, 2]), ints("strides", &[2, 2])],
            ),
            node("Relu", &["pooled"], &["features"], vec![]),
        ],
        inits: vec![],
        inputs: vec![io("images", FLOAT, &[3, 32, 32])],
        outputs: vec![io("features", FLOAT, &[3, 16, 16])],
    }
}

/// The sidecar `vservo.export` writes for `bytes` of `model`.
fn sidecar_for(model: &Model, nhwc: bool, bytes: &[u8]) -> Value {
    let digest: String = Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let (c, h, w) = if nhwc { (4, 16, 16) } else { (3, 16, 16) };
    let input = if nhwc {
        serde_json::json!({"name": model.inputs[0].name, "layout": "nhwc-uint8", "dtype": "uint8",
                           "shape": ["N", 32, 32, 3]})
    } else {
        serde_json::json!({"name": model.inputs[0].name, "layout": "nchw-float", "dtype": "float32",
                           "shape": ["N", 3, 32, 32]})
    };
    serde_json::json!({
        "format": vs_features::onnx::FORMAT,
        "kind": if nhwc { "fuzz:nhwc" } else { "fuzz:nchw" },
        "channels": c,
        "map_size": [h, w],
        "input": input,
        "output": {"name": "features", "dtype": "float32", "shape": ["N", c, h, w]},
        "fingerprint": "0123456789abcdef",
        "onnx": {"bytes": bytes.len(), "sha256": digest},
        "versions": {"torch": "2.5.1", "onnx": "1.17.0", "vservo": "0.1.0"}
    })
}

/// A deterministic 32x32 RGB frame.
fn frame() -> Vec<u8> {
    (0..32 * 32 * 3).map(|i| (i * 37 % 251) as u8).collect()
}

/// Write an export: `dir/f.onnx` and `dir/f.json`.
fn write_export(dir: &Path, model: &[u8], sidecar: &[u8]) -> PathBuf {
    let p = dir.join("f.onnx");
    std::fs::write(&p, model).unwrap();
    std::fs::write(p.with_extension("json"), sidecar).unwrap();
    p
}

/// Open `path` with `backend` and check the promise; use what opened. Returns whether it
/// opened.
fn check_open(
    path: &Path,
    truncated: bool,
    what: &str,
    backend: Backend,
) -> Result<bool, TestCaseError> {
    let name = path.display().to_string();
    let meta = no_panic("OnnxMeta::load", || OnnxMeta::load(path))?;
    let spec = no_panic("FeatureSpec::parse", || {
        FeatureSpec::parse(&format!("onnx:{}", path.display()), None)
    })?;
    prop_assert_eq!(
        meta.is_ok(),
        spec.is_ok(),
        "the spec and the sidecar loader disagree"
    );
    match no_panic("OnnxFeatures::open", || {
        OnnxFeatures::open(path, &options(backend))
    })? {
        Ok(mut f) => {
            prop_assert!(!truncated, "{} was truncated but opened", what);
            prop_assert!(meta.is_ok());
            let m = f.meta().clone();
            let img = frame();
            let (h, w) = m.image;
            // Frames of the sidecar's size; a full-size one only when it is small.
            if h * w <= 1 << 16 {
                let im: Vec<u8> = img.iter().copied().cycle().take(h * w * 3).collect();
                match no_panic("extracting a frame", || f.extract_vec(&[&im[..]], w, h))? {
                    Ok(maps) => {
                        prop_assert_eq!(maps.len(), 1);
                        prop_assert_eq!(maps[0].shape(), (m.channels, m.map.0, m.map.1));
                        prop_assert!(maps[0].data.iter().all(|v| v.is_finite()));
                    }
                    Err(e) => {
                        let msg = e.to_string();
                        prop_assert!(msg.contains("f.onnx"), "no file name in: {}", msg);
                    }
                }
            }
            // Wrong frame sizes are errors.
            let bad = no_panic("extracting a wrong-size frame", || {
                f.extract_vec(&[&img[..10]], 32, 32)
            })?;
            prop_assert!(bad.is_err());
            let _ = (f.kind(), f.channels(), f.fingerprint(), f.map_size(32, 32));
            Ok(true)
        }
        Err(e) => {
            let msg = no_panic("formatting the error", || e.to_string())?;
            prop_assert!(
                msg.contains(&name) || msg.contains("f.onnx"),
                "{}: the error does not name the file: {}",
                what,
                msg
            );
            Ok(false)
        }
    }
}

#[test]
#[cfg_attr(
    not(feature = "tract"),
    ignore = "needs VSERVO_PYTHON (ONNX Runtime from its venv) or the tract feature"
)]
fn the_hand_encoded_exports_open_and_extract() {
    let dir = scratch("valid");
    for (model, nhwc) in [(nhwc_model(), true), (nchw_model(), false)] {
        let bytes = model.encode();
        let side = sidecar_for(&model, nhwc, &bytes).to_string();
        let p = write_export(&dir, &bytes, side.as_bytes());
        for b in backends() {
            let mut f = OnnxFeatures::open(&p, &options(b))
                .unwrap_or_else(|e| panic!("a valid export does not open with {b:?}: {e}"));
            let maps = f.extract_vec(&[&frame()[..]], 32, 32).unwrap();
            assert_eq!(
                maps[0].shape(),
                if nhwc { (4, 16, 16) } else { (3, 16, 16) }
            );
            assert!(maps[0].data.iter().any(|&v| v != 0.0));
        }
        // Every truncation of the model is an error (its size is recorded).
        for len in (0..bytes.len()).step_by(3) {
            std::fs::write(&p, &bytes[..len]).unwrap();
            assert!(OnnxFeatures::open(&p, &options(first_backend())).is_err());
        }
        std::fs::write(&p, &bytes).unwrap();
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Graphs on which tract itself panicked or grew memory without bound, before the loader
/// guarded against them: now errors that name the file, on every backend.
#[test]
#[cfg_attr(
    not(feature = "tract"),
    ignore = "needs VSERVO_PYTHON (ONNX Runtime from its venv) or the tract feature"
)]
fn malformed_graphs_found_by_fuzzing_are_errors() {
    let dir = scratch("regressions");
    let mut no_output = nhwc_model();
    no_output.outputs[0].name = String::new(); // tract: "no entry found for key"
                                               // tract: index out of bounds (AveragePool padding), for each of these
    let mut no_kernel = nchw_model();
    no_kernel.nodes[0].attrs[0] = ints("kernel_shape", &[]);
    let mut no_strides = nchw_model();
    no_strides.nodes[0].attrs[1] = ints("strides", &[]);
    let mut no_pads = nchw_model();
    no_pads.nodes[0].attrs.push(ints("pads", &[]));
    let mut not_a_permutation = nhwc_model();
    not_a_permutation.nodes[1].attrs[0] = ints("perm", &[0, 3, 1, 0]); // tract: OOM
    for (what, model, nhwc) in [
        ("graph output naming no tensor", no_output, true),
        ("pool with kernel_shape []", no_kernel, false),
        ("pool with strides []", no_strides, false),
        ("pool with pads []", no_pads, false),
        ("Transpose perm [0, 3, 1, 0]", not_a_permutation, true),
    ] {
        let bytes = model.encode();
        let side = sidecar_for(&model, nhwc, &bytes).to_string();
        let p = write_export(&dir, &bytes, side.as_bytes());
        for b in backends() {
            let r = catch_unwind(AssertUnwindSafe(|| OnnxFeatures::open(&p, &options(b))));
            match r {
                Ok(Err(e)) => assert!(e.to_string().contains("f.onnx"), "{what} ({b:?}): {e}"),
                Ok(Ok(_)) => panic!("{what} opened with {b:?}"),
                Err(_) => panic!("{what}: OnnxFeatures::open panicked with {b:?}"),
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------------------------
// Mutated sidecars

fn json_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        4 => prop_oneof![
            Just(0i64),
            Just(1),
            Just(2),
            Just(3),
            Just(4),
            Just(16),
            Just(32),
            Just(64),
            Just(-1),
            Just(1 << 20),
            Just(1 << 31),
            Just(1 << 40),
            Just(i64::MAX),
            Just(i64::MIN)
        ]
        .prop_map(Value::from),
        1 => Just(Value::from(u64::MAX)),
        1 => prop_oneof![Just(1.5f64), Just(-0.0), Just(1e300), Just(4.0)].prop_map(Value::from),
        1 => Just(Value::Null),
        1 => any::<bool>().prop_map(Value::from),
        3 => prop_oneof![
            Just(""),
            Just("N"),
            Just("batch"),
            Just("uint8"),
            Just("float32"),
            Just("float16"),
            Just("int64"),
            Just("nhwc-uint8"),
            Just("nchw-float"),
            Just("nhwc-float"),
            Just("images"),
            Just("features"),
            Just("f"),
            Just("vservo-onnx-features/1"),
            Just("vservo-onnx-features/2"),
            Just("FFFF"),
            Just("e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855")
        ]
        .prop_map(Value::from),
        1 => Just(serde_json::json!([])),
        1 => Just(serde_json::json!({})),
        1 => Just(serde_json::json!(["N", 32, 32, 3])),
        1 => Just(serde_json::json!(["N", 3, 32, 32])),
        1 => Just(serde_json::json!([1, 4, 16, 16])),
        1 => Just(serde_json::json!(["N", 4, 16, 16, 1])),
        1 => Just(serde_json::json!([16, 16])),
        1 => Just(serde_json::json!([0, 16])),
    ]
}

/// Member names an `Add` edit may insert into the sidecar.
const ADDED_MEMBERS: &[&str] = &["format", "layout", "map_size", "fingerprint", "extra", ""];

#[test]
#[cfg_attr(
    not(feature = "tract"),
    ignore = "needs VSERVO_PYTHON (ONNX Runtime from its venv) or the tract feature"
)]
fn onnx_sidecar_json_never_panics() {
    let dir = scratch("sidecar");
    let exports: Vec<(Vec<u8>, String)> = [(nhwc_model(), true), (nchw_model(), false)]
        .into_iter()
        .map(|(m, nhwc)| {
            let b = m.encode();
            let s = sidecar_for(&m, nhwc, &b).to_string();
            (b, s)
        })
        .collect();
    let tried = AtomicUsize::new(0);
    let opened = AtomicUsize::new(0);
    // Systematic: truncations of each sidecar.
    for (model, side) in &exports {
        for len in (0..side.len()).step_by((side.len() / 60).max(1)) {
            let p = write_export(&dir, model, &side.as_bytes()[..len]);
            tried.fetch_add(1, Ordering::Relaxed);
            if let Err(e) = check_open(&p, true, "the sidecar", first_backend()) {
                panic!("sidecar truncated to {len} bytes: {e}");
            }
        }
    }
    let strategy = (
        prop::sample::select(vec![0usize, 1]),
        prop::collection::vec(json::edits(json_value().boxed(), ADDED_MEMBERS), 1..=3),
    );
    let result = runner().run(&strategy, |(k, edits)| {
        let (model, side) = &exports[k];
        let (bytes, truncated) = json::apply(side, &edits);
        let p = write_export(&dir, model, &bytes);
        tried.fetch_add(1, Ordering::Relaxed);
        if check_open(&p, truncated, "the sidecar", first_backend())? {
            opened.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    eprintln!(
        "fuzz OnnxFeatures::open (sidecar JSON): {} inputs tried ({} generated cases, {} opened)",
        tried.load(Ordering::Relaxed),
        cases(),
        opened.load(Ordering::Relaxed)
    );
    std::fs::remove_dir_all(&dir).ok();
    if let Err(e) = result {
        panic!("sidecar: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// Mutated model bytes

#[derive(Clone, Debug)]
enum ByteEdit {
    Truncate(Index),
    FlipBit(Index, u8),
    SetByte(Index, u8),
    /// Insert a byte (a varint continuation, a wire type, a length).
    Insert(Index, u8),
}

fn byte_edit() -> impl Strategy<Value = ByteEdit> {
    prop_oneof![
        1 => any::<Index>().prop_map(ByteEdit::Truncate),
        4 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| ByteEdit::FlipBit(i, b)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| ByteEdit::SetByte(i, b)),
        1 => (any::<Index>(), prop_oneof![Just(0x80u8), Just(0xff), Just(0x0a), Just(0x08), Just(0)])
            .prop_map(|(i, b)| ByteEdit::Insert(i, b)),
    ]
}

/// Returns the bytes and whether the untouched original was cut.
fn apply_bytes(original: &[u8], edits: &[ByteEdit]) -> (Vec<u8>, bool) {
    let mut b = original.to_vec();
    let mut truncated = false;
    for (n, e) in edits.iter().enumerate() {
        match e {
            ByteEdit::Truncate(i) => truncated |= bytes::truncate(&mut b, i) && n == 0,
            ByteEdit::FlipBit(i, bit) => bytes::flip_bit(&mut b, i, *bit),
            ByteEdit::SetByte(i, x) => bytes::set_byte(&mut b, i, *x),
            ByteEdit::Insert(i, x) => {
                let k = i.index(b.len() + 1);
                b.insert(k, *x);
            }
        }
    }
    (b, truncated)
}

#[test]
#[cfg_attr(
    not(feature = "tract"),
    ignore = "needs VSERVO_PYTHON (ONNX Runtime from its venv) or the tract feature"
)]
fn onnx_model_bytes_never_panic() {
    let dir = scratch("model-bytes");
    let exports: Vec<(Model, bool)> = vec![(nhwc_model(), true), (nchw_model(), false)];
    let tally = Tally::new();
    let strategy = (
        prop::sample::select(vec![0usize, 1]),
        prop::collection::vec(byte_edit(), 1..=3),
        prop::bool::weighted(0.75),
    );
    let result = runner().run(&strategy, |(k, edits, resync)| {
        let (model, nhwc) = &exports[k];
        let original = model.encode();
        let (bytes, truncated) = apply_bytes(&original, &edits);
        // The sidecar as exported, or one that records the changed file's size and digest.
        let side = sidecar_for(model, *nhwc, if resync { &bytes } else { &original });
        let p = write_export(&dir, &bytes, side.to_string().as_bytes());
        let changed = bytes != original;
        tally.open_each(&p, truncated && !resync, "the model", |ok| {
            prop_assert!(
                !(ok && changed && !resync),
                "a changed model opened with the sidecar of the original"
            );
            Ok(())
        })
    });
    tally.report("model bytes", &dir);
    if let Err(e) = result {
        panic!("model bytes: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// Structurally mutated graphs

#[derive(Clone, Debug)]
enum GraphEdit {
    Op(Index, &'static str),
    /// Set an attribute (an existing one by index, or a new one by name).
    Attr(Index, Index, AttrValue),
    NewAttr(Index, &'static str, AttrValue),
    DropAttr(Index, Index),
    /// Rename a node's k-th input or output edge.
    Edge(Index, Index, bool, &'static str),
    DropNode(Index),
    DuplicateNode(Index),
    SwapNodes(Index, Index),
    /// A graph input or output (`false` / `true`): one dimension, the rank, the element type,
    /// the name, no shape at all.
    Dim(bool, Index, Dim),
    Rank(bool, bool),
    Elem(bool, i32),
    IoName(bool, &'static str),
    NoShape(bool),
    ExtraIo(bool),
    InitDim(Index, Index, i64),
    InitRank(Index, bool),
    InitData(Index, bool),
    InitElem(Index, i32),
    InitValue(Index, Index, f32),
    DropInit(Index),
    Opset(i64),
    IrVersion(i64),
}

const OPS: &[&str] = &[
    "Cast",
    "Transpose",
    "AveragePool",
    "MaxPool",
    "Conv",
    "Relu",
    "Identity",
    "Reshape",
    "Add",
    "MatMul",
    "Resize",
    "Softmax",
    "Concat",
    "Unknown",
    "",
];
const ATTR_NAMES: &[&str] = &[
    "to",
    "perm",
    "kernel_shape",
    "strides",
    "pads",
    "dilations",
    "group",
    "auto_pad",
    "axis",
    "ceil_mode",
    "count_include_pad",
];
const EDGES: &[&str] = &[
    "images", "f", "nchw", "pooled", "w", "b", "features", "", "missing",
];

fn small_int() -> impl Strategy<Value = i64> {
    prop_oneof![
        6 => -2i64..=9,
        1 => Just(1 << 16),
        1 => Just(i64::from(i32::MAX)),
        1 => Just(i64::MAX),
        1 => Just(i64::MIN),
    ]
}

fn attr_value() -> impl Strategy<Value = AttrValue> {
    prop_oneof![
        3 => small_int().prop_map(AttrValue::Int),
        4 => prop::collection::vec(small_int(), 0..6).prop_map(AttrValue::Ints),
        1 => prop_oneof![Just(0.5f32), Just(f32::NAN), Just(-1.0), Just(f32::INFINITY)]
            .prop_map(AttrValue::Float),
        1 => prop_oneof![Just("SAME_UPPER"), Just("VALID"), Just("NOTSET"), Just("x")]
            .prop_map(|s| AttrValue::Str(s.to_string())),
    ]
}

fn dim() -> impl Strategy<Value = Dim> {
    prop_oneof![
        6 => small_int().prop_map(Dim::Value),
        1 => prop_oneof![Just("N"), Just("M"), Just(""), Just("?"), Just("N+1"), Just("2*N"), Just("1/2")]
            .prop_map(|s| Dim::Param(s.to_string())),
    ]
}

fn elem() -> impl Strategy<Value = i32> {
    prop_oneof![
        Just(FLOAT),
        Just(UINT8),
        Just(INT64),
        Just(0),
        Just(8),
        Just(10),
        Just(16),
        Just(99)
    ]
}

fn graph_edit() -> impl Strategy<Value = GraphEdit> {
    let idx = any::<Index>;
    prop_oneof![
        2 => (idx(), prop::sample::select(OPS)).prop_map(|(i, o)| GraphEdit::Op(i, o)),
        4 => (idx(), idx(), attr_value()).prop_map(|(n, a, v)| GraphEdit::Attr(n, a, v)),
        2 => (idx(), prop::sample::select(ATTR_NAMES), attr_value())
            .prop_map(|(n, a, v)| GraphEdit::NewAttr(n, a, v)),
        1 => (idx(), idx()).prop_map(|(n, a)| GraphEdit::DropAttr(n, a)),
        2 => (idx(), idx(), any::<bool>(), prop::sample::select(EDGES))
            .prop_map(|(n, k, out, e)| GraphEdit::Edge(n, k, out, e)),
        1 => idx().prop_map(GraphEdit::DropNode),
        1 => idx().prop_map(GraphEdit::DuplicateNode),
        1 => (idx(), idx()).prop_map(|(a, b)| GraphEdit::SwapNodes(a, b)),
        3 => (any::<bool>(), idx(), dim()).prop_map(|(o, i, d)| GraphEdit::Dim(o, i, d)),
        1 => (any::<bool>(), any::<bool>()).prop_map(|(o, a)| GraphEdit::Rank(o, a)),
        1 => (any::<bool>(), elem()).prop_map(|(o, e)| GraphEdit::Elem(o, e)),
        1 => (any::<bool>(), prop::sample::select(EDGES)).prop_map(|(o, n)| GraphEdit::IoName(o, n)),
        1 => any::<bool>().prop_map(GraphEdit::NoShape),
        1 => any::<bool>().prop_map(GraphEdit::ExtraIo),
        2 => (idx(), idx(), small_int()).prop_map(|(t, d, v)| GraphEdit::InitDim(t, d, v)),
        1 => (idx(), any::<bool>()).prop_map(|(t, a)| GraphEdit::InitRank(t, a)),
        1 => (idx(), any::<bool>()).prop_map(|(t, g)| GraphEdit::InitData(t, g)),
        1 => (idx(), elem()).prop_map(|(t, e)| GraphEdit::InitElem(t, e)),
        1 => (idx(), idx(), prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(1e30f32)])
            .prop_map(|(t, k, v)| GraphEdit::InitValue(t, k, v)),
        1 => idx().prop_map(GraphEdit::DropInit),
        1 => prop_oneof![Just(0i64), Just(1), Just(7), Just(13), Just(21), Just(99), Just(-1)]
            .prop_map(GraphEdit::Opset),
        1 => prop_oneof![Just(0i64), Just(3), Just(8), Just(10), Just(99), Just(-1)]
            .prop_map(GraphEdit::IrVersion),
    ]
}

fn apply_graph(m: &mut Model, e: &GraphEdit) {
    let n_nodes = m.nodes.len();
    let n_inits = m.inits.len();
    match e {
        GraphEdit::Op(i, op) if n_nodes > 0 => m.nodes[i.index(n_nodes)].op = op.to_string(),
        GraphEdit::Attr(i, a, v) if n_nodes > 0 => {
            let attrs = &mut m.nodes[i.index(n_nodes)].attrs;
            if !attrs.is_empty() {
                let k = a.index(attrs.len());
                attrs[k].value = v.clone();
            }
        }
        GraphEdit::NewAttr(i, name, v) if n_nodes > 0 => {
            m.nodes[i.index(n_nodes)].attrs.push(Attr {
                name: name.to_string(),
                value: v.clone(),
            })
        }
        GraphEdit::DropAttr(i, a) if n_nodes > 0 => {
            let attrs = &mut m.nodes[i.index(n_nodes)].attrs;
            if !attrs.is_empty() {
                attrs.remove(a.index(attrs.len()));
            }
        }
        GraphEdit::Edge(i, k, out, name) if n_nodes > 0 => {
            let n = &mut m.nodes[i.index(n_nodes)];
            let edges = if *out { &mut n.outputs } else { &mut n.inputs };
            if edges.is_empty() {
                edges.push(name.to_string());
            } else {
                let j = k.index(edges.len());
                edges[j] = name.to_string();
            }
        }
        GraphEdit::DropNode(i) if n_nodes > 0 => {
            m.nodes.remove(i.index(n_nodes));
        }
        GraphEdit::DuplicateNode(i) if n_nodes > 0 => {
            let n = m.nodes[i.index(n_nodes)].clone();
            m.nodes.push(n);
        }
        GraphEdit::SwapNodes(a, b) if n_nodes > 0 => {
            m.nodes.swap(a.index(n_nodes), b.index(n_nodes))
        }
        GraphEdit::Dim(out, i, d) => {
            let v = if *out {
                &mut m.outputs[0]
            } else {
                &mut m.inputs[0]
            };
            if let Some(dims) = v.dims.as_mut().filter(|d| !d.is_empty()) {
                let k = i.index(dims.len());
                dims[k] = d.clone();
            }
        }
        GraphEdit::Rank(out, add) => {
            let v = if *out {
                &mut m.outputs[0]
            } else {
                &mut m.inputs[0]
            };
            if let Some(dims) = v.dims.as_mut() {
                if *add {
                    dims.push(Dim::Value(1));
                } else {
                    dims.pop();
                }
            }
        }
        GraphEdit::Elem(out, e) => {
            let v = if *out {
                &mut m.outputs[0]
            } else {
                &mut m.inputs[0]
            };
            v.elem = *e;
        }
        GraphEdit::IoName(out, n) => {
            let v = if *out {
                &mut m.outputs[0]
            } else {
                &mut m.inputs[0]
            };
            v.name = n.to_string();
        }
        GraphEdit::NoShape(out) => {
            let v = if *out {
                &mut m.outputs[0]
            } else {
                &mut m.inputs[0]
            };
            v.dims = None;
        }
        GraphEdit::ExtraIo(out) => {
            let v = if *out { &mut m.outputs } else { &mut m.inputs };
            let mut extra = v[0].clone();
            extra.name = if *out {
                "pooled".into()
            } else {
                "extra".into()
            };
            v.push(extra);
        }
        GraphEdit::InitDim(t, d, v) if n_inits > 0 => {
            let dims = &mut m.inits[t.index(n_inits)].dims;
            if !dims.is_empty() {
                let k = d.index(dims.len());
                dims[k] = *v;
            }
        }
        GraphEdit::InitRank(t, add) if n_inits > 0 => {
            let dims = &mut m.inits[t.index(n_inits)].dims;
            if *add {
                dims.push(1);
            } else {
                dims.pop();
            }
        }
        GraphEdit::InitData(t, grow) if n_inits > 0 => {
            let init = &mut m.inits[t.index(n_inits)];
            if *grow {
                init.floats.push(0.25);
            } else {
                init.floats.pop();
            }
        }
        GraphEdit::InitElem(t, e) if n_inits > 0 => m.inits[t.index(n_inits)].elem = *e,
        GraphEdit::InitValue(t, k, v) if n_inits > 0 => {
            let f = &mut m.inits[t.index(n_inits)].floats;
            if !f.is_empty() {
                let j = k.index(f.len());
                f[j] = *v;
            }
        }
        GraphEdit::DropInit(t) if n_inits > 0 => {
            m.inits.remove(t.index(n_inits));
        }
        GraphEdit::Opset(v) => m.opset = *v,
        GraphEdit::IrVersion(v) => m.ir_version = *v,
        _ => {}
    }
}

#[test]
#[cfg_attr(
    not(feature = "tract"),
    ignore = "needs VSERVO_PYTHON (ONNX Runtime from its venv) or the tract feature"
)]
fn onnx_model_graphs_never_panic() {
    let dir = scratch("graphs");
    let exports: Vec<(Model, bool)> = vec![(nhwc_model(), true), (nchw_model(), false)];
    let tally = Tally::new();
    let strategy = (
        prop::sample::select(vec![0usize, 1]),
        prop::collection::vec(graph_edit(), 1..=3),
    );
    let result = runner().run(&strategy, |(k, edits)| {
        let (base, nhwc) = &exports[k];
        let mut model = base.clone();
        for e in &edits {
            apply_graph(&mut model, e);
        }
        let bytes = model.encode();
        // The sidecar describes the unchanged graph's input and output, and records these
        // bytes: the graph checks and tract see the change.
        let side = sidecar_for(base, *nhwc, &bytes);
        let p = write_export(&dir, &bytes, side.to_string().as_bytes());
        tally.open_each(&p, false, "the graph", |_| Ok(()))
    });
    tally.report("graphs", &dir);
    if let Err(e) = result {
        panic!("graphs: {e}");
    }
}

/// A fresh scratch directory of this fuzz target.
fn scratch(name: &str) -> PathBuf {
    vs_testkit::scratch("vs-features-fuzz", name)
}
