//! The native ONNX feature runtime: a feature function exported by `python -m vservo.export`
//! (`FILE.onnx` + `FILE.json`) run in-process, with no Python.
//!
//! Two backends behind cargo features (both on by default), measured side by side by
//! `cargo bench --bench onnx` (the README has the table):
//!
//! * [`Backend::Ort`] (`ort`): ONNX Runtime through the `ort` crate, loading
//!   `libonnxruntime.so` at run time ([`find_onnxruntime`]: `ORT_DYLIB_PATH`, or the one the
//!   `onnxruntime` PyPI wheel ships); nothing is downloaded at build time. The default when
//!   the library is found: it runs at ONNX Runtime's own speed;
//! * [`Backend::Tract`] (`tract`): tract-onnx, pure Rust, nothing to install, 3-7x slower on
//!   the dilated depthwise networks here: the fallback that runs everywhere.
//!
//! Loading checks, in order, each failure a [`FeatureError::Onnx`] that names the file: the
//! JSON sidecar (present, this format, sane shapes), the ONNX file (present, the size and
//! SHA-256 the sidecar recorded: a truncated or swapped file is caught before parsing), and
//! the graph's declared input and output (dtype, rank, and every dimension but the batch)
//! against the sidecar. [`crate::check_model`] then matches an extractor with a dynamics
//! model (kind and channels) before the servo runs.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use vs_dynamics::error::{DynamicsError, Result as DynResult};
use vs_dynamics::extractor::{reshape, FeatureExtractor, Frames};
use vs_dynamics::features::FeatureMaps;

use crate::FeatureError;

/// The format tag of the JSON sidecar `vservo.export` writes.
pub const FORMAT: &str = "vservo-onnx-features/1";

/// How the exported graph takes its frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputLayout {
    /// uint8 RGB `(N, H, W, 3)`: the frames as they come.
    NhwcU8,
    /// float32 `(N, 3, H, W)` holding the same 0..255 values.
    NchwF32,
}

impl InputLayout {
    /// The name `vservo.export --layout` takes.
    pub fn name(self) -> &'static str {
        match self {
            Self::NhwcU8 => "nhwc-uint8",
            Self::NchwF32 => "nchw-float",
        }
    }

    /// The input shape for `n` frames of `h` x `w`.
    pub fn shape(self, n: usize, h: usize, w: usize) -> [usize; 4] {
        match self {
            Self::NhwcU8 => [n, h, w, 3],
            Self::NchwF32 => [n, 3, h, w],
        }
    }
}

/// What the JSON sidecar says about an exported feature function.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OnnxMeta {
    /// The feature kind (e.g. "efficientnet-lite0:block3"): the torch extractor's, so models
    /// trained on either run with both.
    pub kind: String,
    /// Channels C of the output maps.
    pub channels: usize,
    /// (H, W) of the output maps (32 x 32).
    pub map: (usize, usize),
    /// (H, W) of the input frames (128 x 128).
    pub image: (usize, usize),
    pub layout: InputLayout,
    pub input_name: String,
    pub output_name: String,
    /// The torch extractor's fingerprint (a digest of its weights file).
    pub fingerprint: String,
    /// Size and SHA-256 (hex) of the ONNX file, as exported.
    pub onnx_bytes: u64,
    pub onnx_sha256: String,
    /// torch / onnx / onnxruntime / vservo versions at export.
    pub versions: serde_json::Value,
}

#[derive(Deserialize)]
struct RawIo {
    name: String,
    dtype: String,
    shape: Vec<serde_json::Value>,
    #[serde(default)]
    layout: Option<String>,
}

#[derive(Deserialize)]
struct RawOnnx {
    bytes: u64,
    sha256: String,
}

#[derive(Deserialize)]
struct RawMeta {
    format: String,
    kind: String,
    channels: usize,
    map_size: [usize; 2],
    input: RawIo,
    output: RawIo,
    #[serde(default)]
    fingerprint: String,
    onnx: RawOnnx,
    #[serde(default)]
    versions: serde_json::Value,
}

/// `FILE.json` beside `FILE.onnx`.
pub fn sidecar_path(onnx: &Path) -> PathBuf {
    onnx.with_extension("json")
}

fn onnx_err(path: &Path, message: impl Into<String>) -> FeatureError {
    FeatureError::Onnx {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// Concrete dims of a sidecar shape after its leading batch entry.
fn tail_dims(
    path: &Path,
    what: &str,
    shape: &[serde_json::Value],
) -> Result<Vec<usize>, FeatureError> {
    if shape.len() != 4 {
        return Err(onnx_err(
            path,
            format!("the sidecar's {what} shape {shape:?} is not of rank 4"),
        ));
    }
    shape[1..]
        .iter()
        .map(|d| {
            d.as_u64().filter(|&v| v > 0).map(|v| v as usize).ok_or_else(|| {
                onnx_err(
                    path,
                    format!("the sidecar's {what} shape {shape:?} has a non-positive or symbolic dimension after the batch"),
                )
            })
        })
        .collect()
}

impl OnnxMeta {
    /// Read and check the JSON sidecar of `onnx` (`FILE.json` beside `FILE.onnx`).
    pub fn load(onnx: &Path) -> Result<Self, FeatureError> {
        let side = sidecar_path(onnx);
        let text = std::fs::read_to_string(&side).map_err(|e| {
            onnx_err(
                onnx,
                format!(
                    "cannot read its JSON sidecar {}: {e}. Export the model with `python -m \
                     vservo.export <extractor>:<layer> --out {}`, which writes both files",
                    side.display(),
                    onnx.display()
                ),
            )
        })?;
        let raw: RawMeta = serde_json::from_str(&text).map_err(|e| {
            onnx_err(
                onnx,
                format!(
                    "its sidecar {} is not a vservo export sidecar: {e}",
                    side.display()
                ),
            )
        })?;
        if raw.format != FORMAT {
            return Err(onnx_err(
                onnx,
                format!(
                    "its sidecar {} has format {:?}, this runtime reads {FORMAT:?}",
                    side.display(),
                    raw.format
                ),
            ));
        }
        let layout = match (raw.input.layout.as_deref(), raw.input.dtype.as_str()) {
            (Some("nhwc-uint8") | None, "uint8") => InputLayout::NhwcU8,
            (Some("nchw-float") | None, "float32") => InputLayout::NchwF32,
            (l, d) => {
                return Err(onnx_err(
                    onnx,
                    format!(
                        "unsupported input layout {l:?} with dtype {d:?} (nhwc-uint8, nchw-float)"
                    ),
                ))
            }
        };
        let it = tail_dims(onnx, "input", &raw.input.shape)?;
        let image = match layout {
            InputLayout::NhwcU8 if it[2] == 3 => (it[0], it[1]),
            InputLayout::NchwF32 if it[0] == 3 => (it[1], it[2]),
            _ => {
                return Err(onnx_err(
                    onnx,
                    format!(
                        "input shape {:?} is not 3-channel {}",
                        raw.input.shape,
                        layout.name()
                    ),
                ))
            }
        };
        if raw.output.dtype != "float32" {
            return Err(onnx_err(
                onnx,
                format!("output dtype {:?}, expected float32", raw.output.dtype),
            ));
        }
        let ot = tail_dims(onnx, "output", &raw.output.shape)?;
        let map = (raw.map_size[0], raw.map_size[1]);
        if ot != [raw.channels, map.0, map.1] || raw.channels == 0 {
            return Err(onnx_err(
                onnx,
                format!(
                    "the sidecar's output shape {:?} disagrees with its {} channels at {}x{}",
                    raw.output.shape, raw.channels, map.0, map.1
                ),
            ));
        }
        if raw.kind.is_empty() {
            return Err(onnx_err(onnx, "the sidecar names no feature kind"));
        }
        Ok(Self {
            kind: raw.kind,
            channels: raw.channels,
            map,
            image,
            layout,
            input_name: raw.input.name,
            output_name: raw.output.name,
            fingerprint: raw.fingerprint,
            onnx_bytes: raw.onnx.bytes,
            onnx_sha256: raw.onnx.sha256.to_ascii_lowercase(),
            versions: raw.versions,
        })
    }

    /// The input shape for a batch of `n` frames.
    pub fn input_shape(&self, n: usize) -> [usize; 4] {
        self.layout.shape(n, self.image.0, self.image.1)
    }

    /// The output shape for a batch of `n` frames.
    pub fn output_shape(&self, n: usize) -> [usize; 4] {
        [n, self.channels, self.map.0, self.map.1]
    }
}

/// Read `onnx` whole and check it against the size and digest the sidecar recorded.
fn read_checked(onnx: &Path, meta: &OnnxMeta) -> Result<Vec<u8>, FeatureError> {
    let mut f =
        std::fs::File::open(onnx).map_err(|e| onnx_err(onnx, format!("cannot open it: {e}")))?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes)
        .map_err(|e| onnx_err(onnx, format!("cannot read it: {e}")))?;
    if bytes.len() as u64 != meta.onnx_bytes {
        return Err(onnx_err(
            onnx,
            format!(
                "it is {} bytes, its sidecar says {} as exported: {}",
                bytes.len(),
                meta.onnx_bytes,
                if (bytes.len() as u64) < meta.onnx_bytes {
                    "truncated? Export it again"
                } else {
                    "replaced or appended to? Export it again"
                }
            ),
        ));
    }
    let digest: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if digest != meta.onnx_sha256 {
        return Err(onnx_err(
            onnx,
            format!(
                "its SHA-256 {digest} is not the {} its sidecar recorded: the file was changed \
                 after export, or the sidecar belongs to another export",
                meta.onnx_sha256
            ),
        ));
    }
    Ok(bytes)
}

/// An ONNX backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Backend {
    /// tract-onnx: pure Rust.
    Tract,
    /// ONNX Runtime, loaded at run time.
    Ort,
}

impl Backend {
    /// The preferred backend when it can run: ort, 4-9x faster than tract on the exported
    /// networks here (see [`OnnxOptions::resolve_backend`] and the README's table).
    pub const DEFAULT: Backend = Backend::Ort;

    /// Parse "tract" or "ort".
    pub fn parse(s: &str) -> Result<Self, FeatureError> {
        match s {
            "tract" => Ok(Self::Tract),
            "ort" | "onnxruntime" => Ok(Self::Ort),
            other => Err(FeatureError::Spec {
                spec: other.to_string(),
                why: "ONNX backends are tract and ort".into(),
            }),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Tract => "tract",
            Self::Ort => "ort",
        }
    }

    /// Whether this build has the backend (cargo features `tract`, `ort`).
    pub fn compiled(self) -> bool {
        match self {
            Self::Tract => cfg!(feature = "tract"),
            Self::Ort => cfg!(feature = "ort"),
        }
    }

    /// The backends this build has, the preferred one first.
    pub fn available() -> Vec<Backend> {
        [Self::Ort, Self::Tract]
            .into_iter()
            .filter(|b| b.compiled())
            .collect()
    }

    /// Frames per graph call: tract runs a batch frame by frame (its per-frame time grows
    /// with the batch: 6 ms at 1, 14 ms at 16 for EfficientNet-Lite0 block3, the activations
    /// leaving the cache), ONNX Runtime takes the whole batch.
    pub fn max_batch(self) -> usize {
        match self {
            Self::Tract => 1,
            Self::Ort => usize::MAX,
        }
    }
}

/// How to open an ONNX feature model.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct OnnxOptions {
    /// The backend; default: see [`OnnxOptions::resolve_backend`].
    pub backend: Option<Backend>,
    /// Intra-op threads; default: the machine's available parallelism.
    pub threads: Option<usize>,
    /// ONNX Runtime's shared library (ort backend); default: [`find_onnxruntime`].
    pub ort_library: Option<PathBuf>,
}

impl OnnxOptions {
    /// The backend these options resolve to: `backend`, else `$VSERVO_ONNX_BACKEND`, else
    /// ort when it is compiled in and ONNX Runtime's library is found ([`find_onnxruntime`]
    /// or `ort_library`), else tract.
    pub fn resolve_backend(&self) -> Result<Backend, FeatureError> {
        let b = match (self.backend, std::env::var("VSERVO_ONNX_BACKEND")) {
            (Some(b), _) => b,
            (None, Ok(s)) if !s.is_empty() => Backend::parse(&s)?,
            _ => {
                let ort_found = Backend::Ort.compiled()
                    && (self.ort_library.is_some() || find_onnxruntime().is_some());
                if ort_found {
                    Backend::Ort
                } else if Backend::Tract.compiled() {
                    Backend::Tract
                } else {
                    return Err(FeatureError::Spec {
                        spec: "onnx".into(),
                        why: if Backend::Ort.compiled() {
                            "this build has only the ort backend and ONNX Runtime's library is \
                             not found: set ORT_DYLIB_PATH to a libonnxruntime.so (`pip install \
                             onnxruntime` ships one), or enable vs-features' `tract` feature"
                                .into()
                        } else {
                            "this build of vs-features has no ONNX backend: enable its `tract` \
                             or `ort` cargo feature"
                                .into()
                        },
                    });
                }
            }
        };
        if !b.compiled() {
            return Err(FeatureError::Spec {
                spec: format!("onnx backend {}", b.name()),
                why: format!(
                    "this build of vs-features lacks it: rebuild with `--features vs-features/{}`",
                    b.name()
                ),
            });
        }
        Ok(b)
    }

    fn resolve_threads(&self) -> usize {
        self.threads
            .filter(|&t| t > 0)
            .or_else(|| std::thread::available_parallelism().ok().map(|n| n.get()))
            .unwrap_or(1)
    }
}

/// Where ONNX Runtime's shared library is, for the ort backend: `$ORT_DYLIB_PATH`, else the
/// `libonnxruntime.so*` inside the onnxruntime wheel of the Python at `$VSERVO_PYTHON` or
/// of a `.venv` in the current directory or above it.
pub fn find_onnxruntime() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let mut venvs = Vec::new();
    if let Some(py) = std::env::var_os("VSERVO_PYTHON").filter(|p| !p.is_empty()) {
        // <venv>/bin/python -> <venv>
        if let Some(v) = Path::new(&py).parent().and_then(Path::parent) {
            venvs.push(v.to_path_buf());
        }
    }
    if let Ok(cwd) = std::env::current_dir() {
        venvs.extend(cwd.ancestors().map(|d| d.join(".venv")));
    }
    venvs.iter().find_map(|v| onnxruntime_in_venv(v))
}

fn onnxruntime_in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = venv.join("lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python"))
        })
        .collect();
    pythons.sort();
    pythons.into_iter().rev().find_map(|py| {
        let capi = py.join("site-packages/onnxruntime/capi");
        let mut libs: Vec<PathBuf> = std::fs::read_dir(&capi)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                    n.starts_with("libonnxruntime.so") || n == "libonnxruntime.dylib"
                })
            })
            .collect();
        libs.sort();
        libs.pop()
    })
}

/// One batch of input, in the graph's layout.
#[derive(Clone, Copy)]
enum Input<'a> {
    U8(&'a [u8]),
    F32(&'a [f32]),
}

/// One run of a graph: the input batch, its shape, and the output shape it must give.
#[derive(Clone, Copy)]
struct Job<'a> {
    shape: [usize; 4],
    input: Input<'a>,
    out_shape: [usize; 4],
}

/// A loaded graph that maps one input batch to one output batch.
trait Engine: Send {
    /// Run `job.input`; write the output (checked against `job.out_shape`) into `out`.
    fn run(&mut self, job: Job<'_>, out: &mut [f32]) -> Result<(), String>;
}

fn check_out_shape(got: &[usize], want: [usize; 4]) -> Result<(), String> {
    if got != want {
        return Err(format!(
            "the graph answered shape {got:?}, expected {want:?}"
        ));
    }
    Ok(())
}

#[cfg(feature = "tract")]
mod tract_backend {
    use std::collections::HashMap;

    use super::*;
    use tract_onnx::prelude::*;
    use tract_onnx::tract_core::model::TypedSimpleState;

    /// Distinct batch sizes with a plan kept at once (a plan is a few hundred KB to MB).
    const MAX_PLANS: usize = 64;

    /// tract optimizes a graph with a concrete batch several times better than one with a
    /// symbolic batch (measured: 8 vs 60 ms per frame for EfficientNet-Lite0 block3), so each
    /// batch size gets its own optimized plan, built on first use (~20 ms).
    pub(super) struct TractEngine {
        typed: TypedModel,
        batch: Option<Symbol>,
        plans: HashMap<usize, TypedSimpleState>,
        executor: Option<tract_linalg::multithread::Executor>,
    }

    fn describe(fact: &TypedFact) -> String {
        format!("{:?} {:?}", fact.datum_type, fact.shape)
    }

    /// Declared dims after the batch must be concrete and equal `want`.
    fn check_fact(
        fact: &TypedFact,
        dt: DatumType,
        want: &[usize],
        what: &str,
    ) -> Result<(), String> {
        let dims: Vec<Option<i64>> = fact.shape.iter().map(|d| d.as_i64()).collect();
        let ok = fact.datum_type == dt
            && dims.len() == 4
            && dims[1..]
                .iter()
                .zip(want)
                .all(|(d, &w)| *d == Some(w as i64));
        if !ok {
            return Err(format!(
                "the graph's {what} is {}, the sidecar expects {dt:?} [N, {}]",
                describe(fact),
                want.iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(())
    }

    /// Run `f`, turning a panic into an error: tract indexes and `expect`s its way through
    /// some malformed graphs (a graph output naming no tensor, a pool with an empty
    /// kernel_shape, strides or pads) instead of erring (found by tests/fuzz_onnx.rs).
    fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, String>) -> Result<T, String> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
            let why = p
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| p.downcast_ref::<&str>().copied())
                .unwrap_or("no message");
            Err(format!(
                "tract failed {what} ({why}): the graph is malformed or not a vservo export"
            ))
        })
    }

    /// Error unless every Transpose's `perm` is a permutation: tract grows memory without
    /// bound on one that is not, e.g. `[0, 3, 1, 0]` (found by tests/fuzz_onnx.rs).
    fn check_permutations(g: &tract_onnx::pb::GraphProto) -> Result<(), String> {
        check_nodes(&g.node)
    }

    fn check_nodes(nodes: &[tract_onnx::pb::NodeProto]) -> Result<(), String> {
        for n in nodes {
            if n.op_type == "Transpose" {
                if let Some(a) = n.attribute.iter().find(|a| a.name == "perm") {
                    let mut seen = vec![false; a.ints.len()];
                    for &p in &a.ints {
                        match usize::try_from(p).ok().filter(|&p| p < seen.len()) {
                            Some(p) if !seen[p] => seen[p] = true,
                            _ => {
                                return Err(format!(
                                    "node {:?}: Transpose perm {:?} is not a permutation",
                                    n.name, a.ints
                                ))
                            }
                        }
                    }
                }
            }
            for a in &n.attribute {
                for g in a.g.iter().chain(&a.graphs) {
                    check_permutations(g)?;
                }
            }
        }
        Ok(())
    }

    impl TractEngine {
        pub(super) fn load(bytes: &[u8], meta: &OnnxMeta, threads: usize) -> Result<Self, String> {
            guarded("reading the graph", || {
                Self::load_unguarded(bytes, meta, threads)
            })
        }

        fn load_unguarded(bytes: &[u8], meta: &OnnxMeta, threads: usize) -> Result<Self, String> {
            let mut r = bytes;
            let onnx = tract_onnx::onnx();
            let proto = onnx
                .proto_model_for_read(&mut r)
                .map_err(|e| format!("tract cannot read the graph: {e:#}"))?;
            if let Some(g) = &proto.graph {
                check_permutations(g)?;
            }
            for f in &proto.functions {
                check_nodes(&f.node)?;
            }
            let model = onnx
                .model_for_proto_model(&proto)
                .map_err(|e| format!("tract cannot read the graph: {e:#}"))?;
            let typed = model
                .into_typed()
                .map_err(|e| format!("tract cannot type the graph: {e:#}"))?;
            if typed.inputs.len() != 1 || typed.outputs.len() != 1 {
                return Err(format!(
                    "the graph has {} inputs and {} outputs, expected 1 and 1",
                    typed.inputs.len(),
                    typed.outputs.len()
                ));
            }
            let (dt, tail) = match meta.layout {
                InputLayout::NhwcU8 => (u8::datum_type(), [meta.image.0, meta.image.1, 3]),
                InputLayout::NchwF32 => (f32::datum_type(), [3, meta.image.0, meta.image.1]),
            };
            let fact = typed.input_fact(0).map_err(|e| e.to_string())?;
            check_fact(fact, dt, &tail, "input")?;
            let batch = match &fact.shape[0] {
                TDim::Sym(s) => Some(s.clone()),
                _ => None,
            };
            let fact = typed.output_fact(0).map_err(|e| e.to_string())?;
            check_fact(
                fact,
                f32::datum_type(),
                &[meta.channels, meta.map.0, meta.map.1],
                "output",
            )?;
            let executor =
                (threads > 1).then(|| tract_linalg::multithread::Executor::multithread(threads));
            let mut engine = Self {
                typed,
                batch,
                plans: HashMap::new(),
                executor,
            };
            // Optimize for one frame now: a graph tract cannot plan fails at load, not later.
            engine.plan(1)?;
            Ok(engine)
        }

        fn plan(&mut self, n: usize) -> Result<&mut TypedSimpleState, String> {
            if !self.plans.contains_key(&n) {
                let model = match &self.batch {
                    Some(sym) => {
                        let subs = HashMap::from([(sym.clone(), TDim::Val(n as i64))]);
                        self.typed
                            .set_symbols(&subs)
                            .map_err(|e| format!("tract: batch {n}: {e:#}"))?
                    }
                    None => {
                        let fixed = self
                            .typed
                            .input_fact(0)
                            .ok()
                            .and_then(|f| f.shape[0].as_i64());
                        if fixed != Some(n as i64) {
                            return Err(format!(
                                "the graph takes a fixed batch of {fixed:?} frames, not {n}: \
                                 export it again (vservo.export makes the batch dynamic)"
                            ));
                        }
                        self.typed.clone()
                    }
                };
                let state = model
                    .into_optimized()
                    .and_then(|m| m.into_runnable())
                    .and_then(|p| p.spawn())
                    .map_err(|e| format!("tract cannot optimize the graph for batch {n}: {e:#}"))?;
                if self.plans.len() >= MAX_PLANS {
                    self.plans.clear();
                }
                self.plans.insert(n, state);
            }
            self.plans
                .get_mut(&n)
                .ok_or_else(|| format!("tract: no plan for batch {n}"))
        }
    }

    impl Engine for TractEngine {
        fn run(&mut self, job: Job<'_>, out: &mut [f32]) -> Result<(), String> {
            let r = guarded("running the graph", || self.run_unguarded(job, out));
            if r.is_err() {
                // A plan that failed (or panicked) mid-run is not reused.
                self.plans.remove(&job.shape[0]);
            }
            r
        }
    }

    impl TractEngine {
        fn run_unguarded(&mut self, job: Job<'_>, out: &mut [f32]) -> Result<(), String> {
            let Job {
                shape,
                input,
                out_shape,
            } = job;
            let t = match input {
                Input::U8(d) => Tensor::from_shape(&shape, d),
                Input::F32(d) => Tensor::from_shape(&shape, d),
            }
            .map_err(|e| format!("tract input: {e:#}"))?;
            let executor = self.executor.clone();
            let state = self.plan(shape[0])?;
            let run = move || state.run(tvec![t.into_tvalue()]);
            let res = match executor {
                Some(ex) => tract_linalg::multithread::multithread_tract_scope(ex, run),
                None => run(),
            }
            .map_err(|e| format!("tract: {e:#}"))?;
            let y = res.first().ok_or("tract: the graph gave no output")?;
            check_out_shape(y.shape(), out_shape)?;
            let plain = y
                .try_as_plain_ram()
                .map_err(|e| format!("tract output: {e:#}"))?;
            let s = plain
                .as_slice::<f32>()
                .map_err(|e| format!("tract output: {e:#}"))?;
            out.copy_from_slice(s);
            Ok(())
        }
    }
}

#[cfg(feature = "ort")]
mod ort_backend {
    use std::sync::{Mutex, OnceLock};

    use super::*;
    use ort::environment::Environment;
    use ort::session::builder::GraphOptimizationLevel;
    use ort::session::Session;
    use ort::value::{TensorElementType, TensorRef, ValueType};

    /// The process-wide ONNX Runtime environment and the library it came from (ort loads
    /// one library per process).
    static ENV: OnceLock<(PathBuf, Environment)> = OnceLock::new();
    static INIT: Mutex<()> = Mutex::new(());

    fn environment(lib: &Path) -> Result<&'static Environment, String> {
        let _guard = INIT
            .lock()
            .map_err(|_| "ort init lock poisoned".to_string())?;
        if let Some((loaded, env)) = ENV.get() {
            if loaded != lib {
                return Err(format!(
                    "ONNX Runtime is already loaded from {} in this process; cannot also load {}",
                    loaded.display(),
                    lib.display()
                ));
            }
            return Ok(env);
        }
        if !lib.is_file() {
            return Err(format!(
                "ONNX Runtime's library {} does not exist. `pip install onnxruntime` (its wheel \
                 ships libonnxruntime.so under onnxruntime/capi/) and set ORT_DYLIB_PATH, or use \
                 the tract backend",
                lib.display()
            ));
        }
        // ort panics (instead of erring) when a library lacks the API version it asks for.
        let built = std::panic::catch_unwind(|| {
            ort::init_from(lib)
                .map_err(|e| format!("cannot load ONNX Runtime from {}: {e}", lib.display()))?
                .with_name("vservo")
                .build()
                .map_err(|e| format!("ONNX Runtime environment: {e}"))
        });
        let env = built.map_err(|_| {
            format!(
                "loading ONNX Runtime from {} failed (is it ONNX Runtime >= 1.17?)",
                lib.display()
            )
        })??;
        let _ = ENV.set((lib.to_path_buf(), env));
        Ok(&ENV.get().ok_or("ONNX Runtime environment vanished")?.1)
    }

    pub(super) struct OrtEngine {
        session: Session,
    }

    fn check_outlet(
        ty: &ValueType,
        et: TensorElementType,
        want: &[usize],
        what: &str,
    ) -> Result<(), String> {
        let ok = match ty {
            ValueType::Tensor { ty, shape, .. } => {
                *ty == et
                    && shape.len() == 4
                    && shape[1..].iter().zip(want).all(|(&d, &w)| d == w as i64)
            }
            _ => false,
        };
        if !ok {
            return Err(format!(
                "the graph's {what} is {ty}, the sidecar expects {et:?} [N, {}]",
                want.iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(())
    }

    impl OrtEngine {
        pub(super) fn load(
            bytes: &[u8],
            meta: &OnnxMeta,
            threads: usize,
            lib: &Path,
        ) -> Result<Self, String> {
            let env = environment(lib)?;
            let err = |e: ort::Error<_>| format!("ONNX Runtime: {e}");
            let session = Session::builder(env)
                .map_err(|e| format!("ONNX Runtime: {e}"))?
                .with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(err)?
                .with_intra_threads(threads)
                .map_err(err)?
                .commit_from_memory(bytes)
                .map_err(|e| format!("ONNX Runtime cannot load the graph: {e}"))?;
            if session.inputs().len() != 1 || session.outputs().len() != 1 {
                return Err(format!(
                    "the graph has {} inputs and {} outputs, expected 1 and 1",
                    session.inputs().len(),
                    session.outputs().len()
                ));
            }
            let (et, tail) = match meta.layout {
                InputLayout::NhwcU8 => (TensorElementType::Uint8, [meta.image.0, meta.image.1, 3]),
                InputLayout::NchwF32 => {
                    (TensorElementType::Float32, [3, meta.image.0, meta.image.1])
                }
            };
            check_outlet(session.inputs()[0].dtype(), et, &tail, "input")?;
            check_outlet(
                session.outputs()[0].dtype(),
                TensorElementType::Float32,
                &[meta.channels, meta.map.0, meta.map.1],
                "output",
            )?;
            Ok(Self { session })
        }
    }

    impl Engine for OrtEngine {
        fn run(&mut self, job: Job<'_>, out: &mut [f32]) -> Result<(), String> {
            let Job {
                shape,
                input,
                out_shape,
            } = job;
            let err = |e: ort::Error| format!("ONNX Runtime: {e}");
            let outputs = match input {
                Input::U8(d) => {
                    let t = TensorRef::from_array_view((shape, d)).map_err(err)?;
                    self.session.run(ort::inputs![t]).map_err(err)?
                }
                Input::F32(d) => {
                    let t = TensorRef::from_array_view((shape, d)).map_err(err)?;
                    self.session.run(ort::inputs![t]).map_err(err)?
                }
            };
            let (s, data) = outputs[0].try_extract_tensor::<f32>().map_err(err)?;
            let got: Vec<usize> = s.iter().map(|&d| d.max(0) as usize).collect();
            check_out_shape(&got, out_shape)?;
            out.copy_from_slice(data);
            Ok(())
        }
    }
}

/// An exported feature function run natively: a [`FeatureExtractor`] with the kind, channels
/// and fingerprint its sidecar records.
pub struct OnnxFeatures {
    path: PathBuf,
    meta: OnnxMeta,
    backend: Backend,
    threads: usize,
    engine: Box<dyn Engine>,
    /// Scratch: the batch in the graph's layout, and its output.
    input_u8: Vec<u8>,
    input_f32: Vec<f32>,
    output: Vec<f32>,
}

impl std::fmt::Debug for OnnxFeatures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxFeatures")
            .field("path", &self.path)
            .field("kind", &self.meta.kind)
            .field("channels", &self.meta.channels)
            .field("backend", &self.backend)
            .field("threads", &self.threads)
            .finish()
    }
}

impl OnnxFeatures {
    /// Load `path` (`FILE.onnx`, with `FILE.json` beside it) with `options`; every check of
    /// the module docs happens here.
    pub fn open(path: impl AsRef<Path>, options: &OnnxOptions) -> Result<Self, FeatureError> {
        let path = path.as_ref();
        let meta = OnnxMeta::load(path)?;
        let bytes = read_checked(path, &meta)?;
        let backend = options.resolve_backend()?;
        let threads = options.resolve_threads();
        let engine: Box<dyn Engine> = match backend {
            #[cfg(feature = "tract")]
            Backend::Tract => Box::new(
                tract_backend::TractEngine::load(&bytes, &meta, threads)
                    .map_err(|m| onnx_err(path, m))?,
            ),
            #[cfg(feature = "ort")]
            Backend::Ort => {
                let lib = options
                    .ort_library
                    .clone()
                    .or_else(find_onnxruntime)
                    .ok_or_else(|| {
                        onnx_err(
                            path,
                            "the ort backend needs ONNX Runtime's shared library: set \
                             ORT_DYLIB_PATH to a libonnxruntime.so (`pip install onnxruntime` \
                             ships one under onnxruntime/capi/), or use the tract backend",
                        )
                    })?;
                Box::new(
                    ort_backend::OrtEngine::load(&bytes, &meta, threads, &lib)
                        .map_err(|m| onnx_err(path, m))?,
                )
            }
            #[allow(unreachable_patterns)]
            other => {
                return Err(FeatureError::Spec {
                    spec: format!("onnx backend {}", other.name()),
                    why: "not compiled in".into(),
                })
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            meta,
            backend,
            threads,
            engine,
            input_u8: Vec::new(),
            input_f32: Vec::new(),
            output: Vec::new(),
        })
    }

    /// What the sidecar says.
    pub fn meta(&self) -> &OnnxMeta {
        &self.meta
    }

    /// The ONNX file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The backend running the graph.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Intra-op threads of the backend.
    pub fn threads(&self) -> usize {
        self.threads
    }

    fn run_err(&self, message: String) -> DynamicsError {
        DynamicsError::Invalid {
            what: format!(
                "ONNX features {} ({})",
                self.path.display(),
                self.backend.name()
            ),
            why: message,
        }
    }
}

impl FeatureExtractor for OnnxFeatures {
    fn kind(&self) -> &str {
        &self.meta.kind
    }

    fn channels(&self) -> usize {
        self.meta.channels
    }

    /// The torch extractor's fingerprint (its weights) marked as computed by this runtime:
    /// the kind matches the torch extractor's (models are interchangeable), the cached
    /// features stay apart (they differ from torch's by ~1e-6 relative).
    fn fingerprint(&self) -> String {
        format!("{}+onnx", self.meta.fingerprint)
    }

    fn map_size(&self, width: usize, height: usize) -> DynResult<(usize, usize)> {
        if (height, width) != self.meta.image {
            return Err(DynamicsError::Invalid {
                what: format!("images for {}", self.path.display()),
                why: format!(
                    "{width}x{height}: this export takes {}x{} frames",
                    self.meta.image.1, self.meta.image.0
                ),
            });
        }
        Ok(self.meta.map)
    }

    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> DynResult<()> {
        let (images, width, height) = (frames.images, frames.width, frames.height);
        let (fh, fw) = self.map_size(width, height)?;
        let plane = self.meta.channels * fh * fw;
        let step = self.backend.max_batch().max(1);
        for (k, (imgs, outs)) in images.chunks(step).zip(out.chunks_mut(step)).enumerate() {
            self.run_chunk(imgs, width, height, outs, plane)
                .map_err(|(i, m)| {
                    self.run_err(match i {
                        Some(i) => format!("{m} in frame #{} of the batch", k * step + i),
                        None => m,
                    })
                })?;
        }
        Ok(())
    }
}

impl OnnxFeatures {
    /// One graph call on `images`; an error carries the frame it concerns, if one.
    fn run_chunk(
        &mut self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        out: &mut [FeatureMaps],
        plane: usize,
    ) -> Result<(), (Option<usize>, String)> {
        let n = images.len();
        let (fh, fw) = self.meta.map;
        let shape = self.meta.input_shape(n);
        let out_shape = self.meta.output_shape(n);
        self.output.resize(n * plane, 0.0);
        let input = match self.meta.layout {
            InputLayout::NhwcU8 => {
                self.input_u8.clear();
                for im in images {
                    self.input_u8.extend_from_slice(im);
                }
                Input::U8(&self.input_u8)
            }
            InputLayout::NchwF32 => {
                let hw = width * height;
                self.input_f32.resize(n * 3 * hw, 0.0);
                for (im, dst) in images.iter().zip(self.input_f32.chunks_exact_mut(3 * hw)) {
                    for (p, px) in im.chunks_exact(3).enumerate() {
                        for c in 0..3 {
                            dst[c * hw + p] = px[c] as f32;
                        }
                    }
                }
                Input::F32(&self.input_f32)
            }
        };
        let job = Job {
            shape,
            input,
            out_shape,
        };
        self.engine
            .run(job, &mut self.output)
            .map_err(|m| (None, m))?;
        for (o, chunk) in out.iter_mut().zip(self.output.chunks_exact(plane)) {
            reshape(o, self.meta.channels, fh, fw);
            o.data.copy_from_slice(chunk);
        }
        if let Some(i) = self.output.iter().position(|v| !v.is_finite()) {
            return Err((Some(i / plane), "non-finite feature value".to_string()));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sidecar(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
        let mut m = serde_json::json!({
            "format": FORMAT, "kind": "efficientnet-lite0:block3", "channels": 40,
            "map_size": [32, 32],
            "input": {"name": "images", "layout": "nhwc-uint8", "dtype": "uint8",
                      "shape": ["N", 128, 128, 3]},
            "output": {"name": "features", "dtype": "float32", "shape": ["N", 40, 32, 32]},
            "fingerprint": "abc", "onnx": {"bytes": 3, "sha256": "00"}, "versions": {}
        });
        edit(&mut m);
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join("f.onnx");
        std::fs::write(p.with_extension("json"), m.to_string()).unwrap();
        p
    }

    #[test]
    fn sidecars_parse_and_inconsistent_ones_are_errors() {
        let dir =
            std::env::temp_dir().join(format!("vs-features-onnx-meta-{}", std::process::id()));
        let m = OnnxMeta::load(&sidecar(&dir.join("ok"), |_| {})).unwrap();
        assert_eq!(
            (m.kind.as_str(), m.channels),
            ("efficientnet-lite0:block3", 40)
        );
        assert_eq!(
            (m.image, m.map, m.layout),
            ((128, 128), (32, 32), InputLayout::NhwcU8)
        );
        assert_eq!(m.input_shape(5), [5, 128, 128, 3]);
        let m = OnnxMeta::load(&sidecar(&dir.join("nchw"), |m| {
            m["input"] = serde_json::json!({"name": "images", "layout": "nchw-float",
                "dtype": "float32", "shape": ["N", 3, 128, 128]});
        }))
        .unwrap();
        assert_eq!(m.input_shape(2), [2, 3, 128, 128]);
        type Edit = fn(&mut serde_json::Value);
        let bad: [(&str, Edit); 6] = [
            ("format", |m| m["format"] = "x/2".into()),
            ("disagrees", |m| m["channels"] = 41.into()),
            ("3-channel", |m| {
                m["input"]["shape"] = serde_json::json!(["N", 128, 128, 4])
            }),
            ("layout", |m| m["input"]["dtype"] = "int64".into()),
            ("rank 4", |m| {
                m["output"]["shape"] = serde_json::json!(["N", 40, 32])
            }),
            ("not a vservo export sidecar", |m| m["kind"] = 3.into()),
        ];
        for (i, (want, edit)) in bad.into_iter().enumerate() {
            let p = sidecar(&dir.join(format!("bad{i}")), edit);
            let e = OnnxMeta::load(&p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("f.onnx"), "{want}: {e}");
        }
        let e = OnnxMeta::load(&dir.join("none/f.onnx"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("JSON sidecar"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn backends_parse_and_resolve() {
        assert_eq!(Backend::parse("tract").unwrap(), Backend::Tract);
        assert_eq!(Backend::parse("onnxruntime").unwrap(), Backend::Ort);
        assert!(Backend::parse("tvm").is_err());
        for b in Backend::available() {
            let o = OnnxOptions {
                backend: Some(b),
                ..OnnxOptions::default()
            };
            assert_eq!(o.resolve_backend().unwrap(), b);
        }
        assert_eq!(Backend::Tract.max_batch(), 1);
    }
}
