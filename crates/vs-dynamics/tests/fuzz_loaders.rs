//! Fuzzing of the vs-dynamics loaders (issue 11): [`DynamicsDataset::load`],
//! [`ModelFile::load`], [`DatasetFeatures::load`] (the cached feature files, F32 and F16),
//! [`TrainCheckpoint::load`] (resumable training) and the theta JSON loader
//! ([`Theta::from_json_str`] / [`Theta::load`]), with proptest-generated truncated,
//! bit-flipped and header-mutated inputs (the safetensors JSON header: tensor shapes, dtypes,
//! offsets, names, the header length; the metadata values: format, version, the model
//! header's levels, channels, n_f, variant, a checkpoint's iteration, batch-stream position,
//! levels and loss history...).
//!
//! The promise checked: every input gives an error that names the file, or a value that is
//! usable (a loaded model drives the servo, a loaded data set trains) — never a panic. A
//! truncated file is always an error. Saving never leaves a partial file: a reader that loads
//! while another thread saves always sees a complete old or new file, and a failed save
//! leaves the previous file and no temporary behind.
//!
//! The default run is short (`VSERVO_FUZZ_CASES`, default 300 generated cases per loader, plus
//! a systematic truncation sweep); set it higher for a long run, e.g.
//! `VSERVO_FUZZ_CASES=20000 cargo test --release -p vs-dynamics --test fuzz_loaders -- --nocapture`.
//! `VSERVO_FUZZ_SEED` picks another deterministic seed. Each test prints how many inputs it
//! fed to its loader.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use vs_dynamics::dataset::FEATURES_FORMAT;
use vs_dynamics::train::TrainCheckpoints;
use vs_dynamics::{
    BilinearDynamics, BoxMode, DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype,
    FeatureMaps, FeaturePyramid, ModelFile, ServoPolicy, Standardizer, Theta, TrainCheckpoint,
    TrainParams, Variant,
};
use vs_testkit::{fuzz_cases as cases, fuzz_runner as runner, no_panic};

// ---------------------------------------------------------------------------------------------
// Harness (vs-testkit)

/// Files left in `dir` whose name marks a temporary of an atomic write.
fn temporaries(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp") || n.starts_with(".tmp"))
        .collect()
}

/// Remove the scratch directory `dir` after checking that no atomic write left a temporary.
fn remove_scratch(dir: &Path) {
    let left = temporaries(dir);
    assert!(left.is_empty(), "{left:?}");
    std::fs::remove_dir_all(dir).ok();
}

// ---------------------------------------------------------------------------------------------
// Mutations of a safetensors file

/// One change to a file's bytes.
#[derive(Clone, Debug)]
enum Mutation {
    /// Keep only the first `len` bytes (`len` < the current length).
    Truncate(Index),
    /// Flip bit `bit` of byte `at`.
    FlipBit(Index, u8),
    /// Overwrite a byte of the JSON header (not the data) with `value`.
    HeaderByte(Index, u8),
    /// A structured change of the JSON header.
    Header(HeaderMutation),
    /// Replace the 8-byte header length.
    LengthPrefix(u64),
}

#[derive(Clone, Debug)]
enum HeaderMutation {
    /// Set one dimension of one tensor's shape.
    ShapeDim(Index, Index, u64),
    /// Append or drop a dimension.
    ShapeRank(Index, bool, u64),
    Dtype(Index, &'static str),
    /// Set the start (`false`) or end offset of one tensor.
    Offset(Index, bool, u64),
    /// Shift one tensor's offsets by a signed amount.
    OffsetShift(Index, i64),
    DeleteTensor(Index),
    RenameTensor(Index, &'static str),
    /// Set a metadata value (one of the file's keys or a known key) to a string.
    Meta(Index, String),
    DeleteMeta(Index),
    /// Set one field of the model header (the JSON inside `__metadata__["header"]`).
    ModelField(&'static str, Value),
    /// The model header's level sizes.
    Levels(Vec<(u64, u64)>),
    /// Replace `__metadata__` by a non-object, or the header by garbage JSON.
    Garbage(Value),
    /// Set the metadata value under a given key (a loader's own keys: iteration, levels...).
    NamedMeta(&'static str, String),
}

fn interesting_u64() -> impl Strategy<Value = u64> {
    prop_oneof![
        4 => 0u64..=70,
        1 => Just(127u64),
        1 => Just(128u64),
        1 => Just(1u64 << 20),
        1 => Just(1u64 << 31),
        1 => Just(u32::MAX as u64),
        1 => Just(1u64 << 32),
        1 => Just(1u64 << 62),
        1 => Just(u64::MAX / 2),
        1 => Just(u64::MAX),
        2 => any::<u64>(),
    ]
}

fn interesting_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        interesting_u64().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        Just(Value::from(-1)),
        Just(Value::from(1.5)),
        Just(Value::Null),
        Just(Value::Bool(true)),
        Just(Value::from("")),
        Just(Value::from("fully_connected")),
        Just(Value::from("locally_connected")),
        Just(Value::from("conv")),
        Just(Value::from("pixels")),
        Just(serde_json::json!([])),
        Just(serde_json::json!([[8, 8]])),
        Just(serde_json::json!({})),
        "[a-z_]{0,12}".prop_map(Value::from),
    ]
}

fn meta_string() -> impl Strategy<Value = String> {
    prop_oneof![
        Just(String::new()),
        Just("1".to_string()),
        Just("2".to_string()),
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("99999999999999999999".to_string()),
        Just("vservo.dynamics_model".to_string()),
        Just("vservo.dynamics_dataset".to_string()),
        Just("pixels".to_string()),
        Just("{".to_string()),
        Just("null".to_string()),
        interesting_value().prop_map(|v| v.to_string()),
        "\\PC{0,16}",
    ]
}

const DTYPES: &[&str] = &[
    "F32", "F64", "F16", "BF16", "U8", "I8", "U16", "I16", "U32", "I32", "U64", "I64", "BOOL",
    "F8_E4M3", "XYZ", "",
];
const NAMES: &[&str] = &[
    "level0.w",
    "level0.b",
    "level1.w",
    "level2.b",
    "level3.w",
    "standardizer.mean",
    "standardizer.std",
    "images",
    "actions",
    "car_models",
    "features",
    "__metadata__",
    "",
];
const MODEL_FIELDS: &[&str] = &[
    "format_version",
    "feature_kind",
    "channels",
    "levels",
    "n_f",
    "variant",
    "standardization",
    "w_layout",
    "b_layout",
];

fn header_mutation() -> impl Strategy<Value = HeaderMutation> {
    let levels = prop::collection::vec(
        prop_oneof![
            3 => (0u64..=40, 0u64..=40),
            1 => (interesting_u64(), interesting_u64()),
        ],
        0..5,
    );
    prop_oneof![
        3 => (any::<Index>(), any::<Index>(), interesting_u64())
            .prop_map(|(t, d, v)| HeaderMutation::ShapeDim(t, d, v)),
        1 => (any::<Index>(), any::<bool>(), interesting_u64())
            .prop_map(|(t, add, v)| HeaderMutation::ShapeRank(t, add, v)),
        2 => (any::<Index>(), prop::sample::select(DTYPES))
            .prop_map(|(t, d)| HeaderMutation::Dtype(t, d)),
        2 => (any::<Index>(), any::<bool>(), interesting_u64())
            .prop_map(|(t, end, v)| HeaderMutation::Offset(t, end, v)),
        2 => (any::<Index>(), prop_oneof![-64i64..=64, any::<i64>()])
            .prop_map(|(t, d)| HeaderMutation::OffsetShift(t, d)),
        1 => any::<Index>().prop_map(HeaderMutation::DeleteTensor),
        1 => (any::<Index>(), prop::sample::select(NAMES))
            .prop_map(|(t, n)| HeaderMutation::RenameTensor(t, n)),
        3 => (any::<Index>(), meta_string()).prop_map(|(k, v)| HeaderMutation::Meta(k, v)),
        1 => any::<Index>().prop_map(HeaderMutation::DeleteMeta),
        4 => (prop::sample::select(MODEL_FIELDS), interesting_value())
            .prop_map(|(f, v)| HeaderMutation::ModelField(f, v)),
        4 => levels.prop_map(HeaderMutation::Levels),
        1 => interesting_value().prop_map(HeaderMutation::Garbage),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        2 => any::<Index>().prop_map(Mutation::Truncate),
        3 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| Mutation::FlipBit(i, b)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::HeaderByte(i, b)),
        8 => header_mutation().prop_map(Mutation::Header),
        1 => interesting_u64().prop_map(Mutation::LengthPrefix),
    ]
}

/// Split a safetensors file into its parsed JSON header and its data bytes.
fn split(bytes: &[u8]) -> Option<(serde_json::Map<String, Value>, &[u8])> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?) as usize;
    let end = 8usize.checked_add(n)?;
    let h: Value = serde_json::from_slice(bytes.get(8..end)?).ok()?;
    Some((h.as_object()?.clone(), &bytes[end..]))
}

fn join(header: &Value, data: &[u8]) -> Vec<u8> {
    let mut hb = serde_json::to_vec(header).unwrap();
    while hb.len() % 8 != 0 {
        hb.push(b' ');
    }
    let mut out = (hb.len() as u64).to_le_bytes().to_vec();
    out.extend(hb);
    out.extend(data);
    out
}

/// Tensor names of a header, sorted (the `__metadata__` entry excluded).
fn tensor_names(h: &serde_json::Map<String, Value>) -> Vec<String> {
    let mut v: Vec<String> = h.keys().filter(|k| *k != "__metadata__").cloned().collect();
    v.sort();
    v
}

fn apply_header(h: &mut serde_json::Map<String, Value>, m: &HeaderMutation) {
    let names = tensor_names(h);
    let pick = |i: &Index| (!names.is_empty()).then(|| names[i.index(names.len())].clone());
    let as_u64 = |v: &Value| v.as_u64().unwrap_or(0);
    match m {
        HeaderMutation::ShapeDim(t, d, v) => {
            if let Some(shape) = pick(t)
                .and_then(|n| h.get_mut(&n))
                .and_then(|e| e.get_mut("shape"))
                .and_then(Value::as_array_mut)
            {
                if !shape.is_empty() {
                    let k = d.index(shape.len());
                    shape[k] = Value::from(*v);
                }
            }
        }
        HeaderMutation::ShapeRank(t, add, v) => {
            if let Some(shape) = pick(t)
                .and_then(|n| h.get_mut(&n))
                .and_then(|e| e.get_mut("shape"))
                .and_then(Value::as_array_mut)
            {
                if *add {
                    shape.push(Value::from(*v));
                } else {
                    shape.pop();
                }
            }
        }
        HeaderMutation::Dtype(t, d) => {
            if let Some(e) = pick(t).and_then(|n| h.get_mut(&n)) {
                e["dtype"] = Value::from(*d);
            }
        }
        HeaderMutation::Offset(t, end, v) => {
            if let Some(off) = pick(t)
                .and_then(|n| h.get_mut(&n))
                .and_then(|e| e.get_mut("data_offsets"))
                .and_then(Value::as_array_mut)
            {
                if off.len() == 2 {
                    off[usize::from(*end)] = Value::from(*v);
                }
            }
        }
        HeaderMutation::OffsetShift(t, d) => {
            if let Some(off) = pick(t)
                .and_then(|n| h.get_mut(&n))
                .and_then(|e| e.get_mut("data_offsets"))
                .and_then(Value::as_array_mut)
            {
                for o in off.iter_mut() {
                    *o = Value::from(as_u64(o).wrapping_add_signed(*d));
                }
            }
        }
        HeaderMutation::DeleteTensor(t) => {
            if let Some(n) = pick(t) {
                h.remove(&n);
            }
        }
        HeaderMutation::RenameTensor(t, new) => {
            if let Some(n) = pick(t) {
                if let Some(e) = h.remove(&n) {
                    h.insert(new.to_string(), e);
                }
            }
        }
        HeaderMutation::Meta(k, v) => {
            if let Some(meta) = h.get_mut("__metadata__").and_then(Value::as_object_mut) {
                let mut keys: Vec<String> = meta.keys().cloned().collect();
                keys.extend(
                    ["format", "format_version", "header", "feature_kind"].map(String::from),
                );
                let key = keys[k.index(keys.len())].clone();
                meta.insert(key, Value::from(v.clone()));
            }
        }
        HeaderMutation::DeleteMeta(k) => {
            if let Some(meta) = h.get_mut("__metadata__").and_then(Value::as_object_mut) {
                let keys: Vec<String> = meta.keys().cloned().collect();
                if !keys.is_empty() {
                    meta.remove(&keys[k.index(keys.len())]);
                }
            }
        }
        HeaderMutation::ModelField(f, v) => edit_model_header(h, |mh| {
            mh.insert(f.to_string(), v.clone());
        }),
        HeaderMutation::Levels(levels) => edit_model_header(h, |mh| {
            mh.insert("levels".into(), serde_json::json!(levels));
        }),
        HeaderMutation::Garbage(v) => {
            h.insert("__metadata__".into(), v.clone());
        }
        HeaderMutation::NamedMeta(k, v) => {
            if let Some(meta) = h.get_mut("__metadata__").and_then(Value::as_object_mut) {
                meta.insert(k.to_string(), Value::from(v.clone()));
            }
        }
    }
}

/// Edit the JSON of a model file's `__metadata__["header"]` (a string holding JSON).
fn edit_model_header(
    h: &mut serde_json::Map<String, Value>,
    f: impl FnOnce(&mut serde_json::Map<String, Value>),
) {
    let Some(meta) = h.get_mut("__metadata__").and_then(Value::as_object_mut) else {
        return;
    };
    let Some(mut mh) = meta
        .get("header")
        .and_then(Value::as_str)
        .and_then(|s| serde_json::from_str::<Value>(s).ok())
    else {
        return;
    };
    if let Some(obj) = mh.as_object_mut() {
        f(obj);
        meta.insert("header".into(), Value::from(mh.to_string()));
    }
}

/// Apply `mutations` in order; returns the bytes and whether any step truncated them.
fn mutate(original: &[u8], mutations: &[Mutation]) -> (Vec<u8>, bool) {
    let mut bytes = original.to_vec();
    let mut truncated = false;
    for m in mutations {
        match m {
            Mutation::Truncate(i) => truncated |= vs_testkit::bytes::truncate(&mut bytes, i),
            Mutation::FlipBit(i, b) => vs_testkit::bytes::flip_bit(&mut bytes, i, *b),
            Mutation::HeaderByte(i, v) => {
                let n = bytes
                    .get(..8)
                    .map_or(0, |p| u64::from_le_bytes(p.try_into().unwrap()) as usize);
                let n = n.min(bytes.len().saturating_sub(8));
                if n > 0 {
                    bytes[8 + i.index(n)] = *v;
                }
            }
            Mutation::LengthPrefix(v) => {
                if bytes.len() >= 8 {
                    bytes[..8].copy_from_slice(&v.to_le_bytes());
                }
            }
            Mutation::Header(hm) => {
                if let Some((mut h, data)) = split(&bytes) {
                    apply_header(&mut h, hm);
                    bytes = join(&Value::Object(h), data);
                }
            }
        }
    }
    (bytes, truncated)
}

// ---------------------------------------------------------------------------------------------
// The files fuzzed

/// A small pixel model (3 channels, 32/16/8, n_f = 1) with random weights: the image path of
/// the servo applies to it.
fn pixel_model(variant: Variant) -> ModelFile {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let sizes: &[(usize, usize)] = match variant {
        Variant::LocallyConnected => &[(32, 32), (16, 16), (8, 8)],
        Variant::FullyConnected => &[(4, 4), (2, 2)],
    };
    let mut d = BilinearDynamics::glorot(3, sizes, variant, 1, &mut rng).unwrap();
    for l in &mut d.levels {
        for b in &mut l.b {
            *b = rng.random_range(-0.1..0.1);
        }
    }
    ModelFile {
        feature_kind: "pixels".into(),
        dynamics: d,
        standardizer: Some(Standardizer {
            mean: vec![120.0, 110.0, 100.0],
            std: vec![60.0, 50.0, 40.0],
        }),
    }
}

/// A layout for [`raw_model_bytes`]: possibly invalid, always small.
#[derive(Clone, Debug)]
struct RawLayout {
    channels: usize,
    levels: Vec<(usize, usize)>,
    n_f: usize,
    fully_connected: bool,
    standardization: bool,
    /// Put this value at this position of the first tensor (NaN, inf, or a normal number).
    poke: Option<(Index, f32)>,
}

fn raw_layout() -> impl Strategy<Value = RawLayout> {
    let sizes = prop_oneof![
        // mostly pyramids of some depth, sometimes anything
        3 => (1usize..=5, 0usize..4).prop_map(|(k, depth)| {
            (0..depth.max(1)).map(|l| ((4 << k) >> l, (4 << k) >> l)).collect::<Vec<_>>()
        }),
        2 => prop::collection::vec((0usize..=34, 0usize..=34), 0..4),
    ];
    (
        0usize..=3,
        sizes,
        0usize..=5,
        prop::bool::weighted(0.2),
        any::<bool>(),
        prop::option::weighted(
            0.3,
            (
                any::<Index>(),
                prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(1.0f32)],
            ),
        ),
    )
        .prop_map(
            |(channels, levels, n_f, fc, standardization, poke)| RawLayout {
                channels,
                // keep the dense variant small: (HW)^2 weights per channel and term
                levels: if fc {
                    levels
                        .into_iter()
                        .map(|(h, w)| (h.min(8), w.min(8)))
                        .collect()
                } else {
                    levels
                },
                n_f,
                fully_connected: fc,
                standardization,
                poke,
            },
        )
}

/// A model file written by hand for any layout, with tensors whose shapes agree with its header
/// (what `ModelFile::save` would write if it did not check): level sizes that are not a
/// pyramid, even n_f, no channels, NaN weights...
fn raw_model_bytes(l: &RawLayout) -> Vec<u8> {
    let (c, nf) = (l.channels, l.n_f);
    let mut tensors: Vec<(String, Vec<usize>)> = Vec::new();
    for (k, &(h, w)) in l.levels.iter().enumerate() {
        let (ws, bs) = if l.fully_connected {
            (vec![c, h * w, 5, h * w], vec![c, h * w, 5])
        } else {
            (vec![c, h, 5, nf, nf, w], vec![c, h, 5, w])
        };
        tensors.push((format!("level{k}.w"), ws));
        tensors.push((format!("level{k}.b"), bs));
    }
    if l.standardization {
        tensors.push(("standardizer.mean".into(), vec![c]));
        tensors.push(("standardizer.std".into(), vec![c]));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut header = serde_json::Map::new();
    let mut data: Vec<u8> = Vec::new();
    for (i, (name, shape)) in tensors.iter().enumerate() {
        let n: usize = shape.iter().product();
        let mut vals: Vec<f32> = (0..n)
            .map(|_| {
                if name.ends_with(".std") {
                    rng.random_range(0.5..2.0)
                } else {
                    rng.random_range(-0.1..0.1)
                }
            })
            .collect();
        if let (0, Some((at, v))) = (i, l.poke) {
            if n > 0 {
                vals[at.index(n)] = v;
            }
        }
        let start = data.len();
        data.extend(vals.iter().flat_map(|v| v.to_le_bytes()));
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let model_header = serde_json::json!({
        "format_version": 1,
        "feature_kind": "pixels",
        "channels": c,
        "levels": l.levels,
        "n_f": nf,
        "variant": if l.fully_connected { "fully_connected" } else { "locally_connected" },
        "standardization": l.standardization,
        "w_layout": "C,H,T,DY,DX,W",
        "b_layout": "C,H,T,W",
    });
    header.insert(
        "__metadata__".into(),
        serde_json::json!({
            "format": "vservo.dynamics_model",
            "format_version": "1",
            "header": model_header.to_string(),
        }),
    );
    join(&Value::Object(header), &data)
}

fn small_dataset(with_features: bool) -> DynamicsDataset {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let (n, t, h, w) = (3, 2, 32, 32);
    DynamicsDataset {
        n_traj: n,
        horizon: t,
        height: h,
        width: w,
        images: (0..n * (t + 1) * h * w * 3).map(|_| rng.random()).collect(),
        actions: (0..n * t * 4)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        car_models: vec![0, 1, 2],
        features: with_features.then(|| DatasetFeatures {
            kind: "pixels".into(),
            channels: 3,
            height: 8,
            width: 8,
            data: vs_dynamics::FeatureData::from_f32(
                (0..n * (t + 1) * 3 * 64)
                    .map(|_| rng.random_range(0.0..255.0))
                    .collect(),
                vs_dynamics::FeatureDtype::F32,
            ),
        }),
        metadata: BTreeMap::from([("seed".to_string(), "3".to_string())]),
    }
}

fn image(seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..128 * 128 * 3).map(|_| rng.random()).collect()
}

/// Use a model that loaded: build its servo and act (on images when it is a pixel model).
/// Errors are fine; a panic is not.
fn exercise_model(m: &ModelFile) {
    let d = &m.dynamics;
    let _ = d.predict(&zero_pyramid(d), &[0.5, -0.5, 0.25, 0.0]);
    let Ok(mut servo) = ServoPolicy::from_model_file(m, Theta::ones(d.n_cl()), BoxMode::Exact)
    else {
        return;
    };
    let (goal, cur) = (image(1), image(2));
    if servo.set_goal_image(&goal, 128, 128).is_ok() {
        let _ = servo.act_from_image(&cur, 128, 128);
    }
    let y = zero_pyramid(d);
    if servo.set_goal(&y).is_ok() {
        let _ = servo.act(&y);
    }
}

fn zero_pyramid(d: &BilinearDynamics) -> FeaturePyramid {
    FeaturePyramid {
        levels: d
            .level_sizes()
            .iter()
            .map(|&(h, w)| FeatureMaps::zeros(d.channels, h, w))
            .collect(),
    }
}

/// Use a data set that loaded: read every accessor and train on it for two iterations.
fn exercise_dataset(d: &DynamicsDataset) {
    if d.check().is_err() {
        return;
    }
    let _ = d.image(d.n_traj - 1, d.horizon);
    let _ = d.action(d.n_traj - 1, d.horizon - 1);
    let _ = d.feature_maps(d.n_traj - 1, d.horizon);
    let params = TrainParams {
        iterations: 2,
        batch_size: 4,
        val_fraction: 0.0,
        quiet: true,
        ..TrainParams::default()
    };
    let _ = vs_dynamics::train_from_dataset(d, &params, Variant::LocallyConnected, 1);
}

/// Load `bytes` through `load` (from a file in `dir`) and check the promise. Returns whether it
/// loaded.
fn check_load<T>(
    dir: &Path,
    what: &str,
    bytes: &[u8],
    truncated: bool,
    load: impl Fn(&Path) -> vs_dynamics::Result<T>,
    exercise: impl Fn(&T),
    tried: &AtomicUsize,
) -> Result<bool, TestCaseError> {
    let p = dir.join("input.safetensors");
    std::fs::write(&p, bytes).unwrap();
    tried.fetch_add(1, Ordering::Relaxed);
    match no_panic(&format!("{what} on {} bytes", bytes.len()), || load(&p))? {
        Ok(v) => {
            prop_assert!(!truncated, "{what} accepted a truncated file");
            no_panic(&format!("using what {what} returned"), || exercise(&v))?;
            Ok(true)
        }
        Err(e) => {
            let msg = no_panic("formatting the error", || e.to_string())?;
            prop_assert!(
                msg.contains("input.safetensors"),
                "{what}: the error does not name the file: {msg}"
            );
            Ok(false)
        }
    }
}

fn fuzz_safetensors<T>(
    name: &str,
    originals: &[Vec<u8>],
    load: impl Fn(&Path) -> vs_dynamics::Result<T> + Copy,
    exercise: impl Fn(&T) + Copy,
) {
    fuzz_safetensors_with(name, originals, mutation(), load, exercise)
}

/// [`mutation`] or, one time in three, a value of one of a loader's own metadata keys.
fn mutation_or_meta(
    keys: &'static [(&'static str, &'static [&'static str])],
) -> impl Strategy<Value = Mutation> {
    let named = prop::sample::select(keys)
        .prop_flat_map(|(k, values)| {
            (
                Just(k),
                prop_oneof![
                    3 => prop::sample::select(values).prop_map(str::to_string),
                    1 => meta_string(),
                ],
            )
        })
        .prop_map(|(k, v)| Mutation::Header(HeaderMutation::NamedMeta(k, v)));
    prop_oneof![2 => mutation(), 1 => named]
}

/// [`fuzz_safetensors`] with the generated mutations drawn from `mutations`.
fn fuzz_safetensors_with<T>(
    name: &str,
    originals: &[Vec<u8>],
    mutations: impl Strategy<Value = Mutation>,
    load: impl Fn(&Path) -> vs_dynamics::Result<T> + Copy,
    exercise: impl Fn(&T) + Copy,
) {
    let dir = scratch(name);
    let tried = AtomicUsize::new(0);
    let loaded = AtomicUsize::new(0);
    // Systematic: every header byte boundary and a stride through the data, for each original.
    for orig in originals {
        let hdr = 8 + u64::from_le_bytes(orig[..8].try_into().unwrap()) as usize;
        let stride = (orig.len() / 97).max(1);
        let lens = (0..=hdr.min(orig.len()))
            .step_by(7)
            .chain((hdr..orig.len()).step_by(stride))
            .chain([orig.len() - 1]);
        for len in lens {
            let r = check_load(&dir, name, &orig[..len], true, load, exercise, &tried);
            if let Err(e) = r {
                panic!("truncation to {len} bytes: {e}");
            }
        }
    }
    // Generated: 1 to 4 mutations in a row.
    let strategy = (
        prop::sample::select((0..originals.len()).collect::<Vec<_>>()),
        prop::collection::vec(mutations, 1..=4),
    );
    let result = runner().run(&strategy, |(k, muts)| {
        let (bytes, truncated) = mutate(&originals[k], &muts);
        if check_load(&dir, name, &bytes, truncated, load, exercise, &tried)? {
            loaded.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    let n = tried.load(Ordering::Relaxed);
    let summary = format!(
        "fuzz {name}: {n} inputs tried ({} generated cases, {} of them still loadable)",
        cases(),
        loaded.load(Ordering::Relaxed)
    );
    finish(&dir, &summary, name, result);
}

/// [`fuzz_safetensors_with`] the byte mutations and the metadata values of `keys`, for files
/// whose `exercise` saves what loaded again (into the scratch directory `roundtrip`, removed
/// afterwards).
fn fuzz_safetensors_saving_again<T>(
    name: &str,
    roundtrip: &str,
    originals: &[Vec<u8>],
    keys: &'static [(&'static str, &'static [&'static str])],
    load: impl Fn(&Path) -> vs_dynamics::Result<T> + Copy,
    exercise: impl Fn(&T, &Path) + Copy,
) {
    let dir = scratch(roundtrip);
    fuzz_safetensors_with(name, originals, mutation_or_meta(keys), load, |x| {
        exercise(x, &dir)
    });
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------------------------
// Loaders

#[test]
fn model_file_load_never_panics() {
    let originals = saved_files(
        "model-originals",
        [Variant::LocallyConnected, Variant::FullyConnected],
        |v, p| pixel_model(v).save(p).unwrap(),
    );
    fuzz_safetensors(
        "ModelFile::load",
        &originals,
        |p| ModelFile::load(p),
        exercise_model,
    );
}

/// Model files written by hand for random (often invalid) layouts whose tensors agree with the
/// header, then mutated: the layout checks themselves are what is fuzzed here.
#[test]
fn model_file_load_never_panics_on_hand_written_layouts() {
    let dir = scratch("model-layouts");
    let tried = AtomicUsize::new(0);
    let loaded = AtomicUsize::new(0);
    let strategy = (raw_layout(), prop::collection::vec(mutation(), 0..=2));
    let result = runner().run(&strategy, |(layout, muts)| {
        let (bytes, truncated) = mutate(&raw_model_bytes(&layout), &muts);
        let ok = check_load(
            &dir,
            "ModelFile::load",
            &bytes,
            truncated,
            |p| ModelFile::load(p),
            exercise_model,
            &tried,
        )?;
        if ok {
            loaded.fetch_add(1, Ordering::Relaxed);
            // What loads is a pyramid with finite weights.
            let m = ModelFile::load(dir.join("input.safetensors")).unwrap();
            let sizes = m.dynamics.level_sizes();
            prop_assert!(
                sizes
                    .windows(2)
                    .all(|p| p[1].0 * 2 == p[0].0 && p[1].1 * 2 == p[0].1),
                "{:?}",
                sizes
            );
            prop_assert!(m.dynamics.levels.iter().all(|l| l
                .w
                .iter()
                .chain(&l.b)
                .all(|x| x.is_finite())));
        }
        Ok(())
    });
    let summary = format!(
        "fuzz ModelFile::load (hand-written layouts): {} inputs tried ({} loadable)",
        tried.load(Ordering::Relaxed),
        loaded.load(Ordering::Relaxed)
    );
    finish(
        &dir,
        &summary,
        "ModelFile::load on hand-written layouts",
        result,
    );
}

#[test]
fn dataset_load_never_panics() {
    let originals = saved_files("dataset-originals", [false, true], |f, p| {
        small_dataset(f).save(p).unwrap()
    });
    fuzz_safetensors(
        "DynamicsDataset::load",
        &originals,
        |p| DynamicsDataset::load(p),
        exercise_dataset,
    );
}

/// The cached feature files of `DatasetFeatures::save` (one set of images serves every
/// extractor): F32 and F16 storage, square and non-square maps, with provenance entries.
#[test]
fn dataset_features_load_never_panics() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let shapes = [
        ("pixels", 3, 8, 8, 9, FeatureDtype::F32),
        ("efficientnet-lite0:block3", 5, 4, 6, 7, FeatureDtype::F16),
    ];
    let originals = saved_files("features-originals", shapes, |shape, p| {
        let (kind, c, h, w, frames, dtype) = shape;
        let f = DatasetFeatures {
            kind: kind.into(),
            channels: c,
            height: h,
            width: w,
            data: FeatureData::from_f32(
                (0..frames * c * h * w)
                    .map(|_| rng.random_range(-3.0..255.0))
                    .collect(),
                dtype,
            ),
        };
        let provenance = BTreeMap::from([
            ("dataset".to_string(), "0123abcd".to_string()),
            ("fingerprint".to_string(), format!("{kind}+weights")),
        ]);
        f.save(p, &provenance).unwrap();
        assert_eq!(DatasetFeatures::load(p).unwrap(), f);
    });
    const KEYS: &[(&str, &[&str])] = &[
        (
            "format",
            &[
                FEATURES_FORMAT,
                "vservo.dynamics_dataset",
                "vservo.dynamics_model",
                "",
            ],
        ),
        ("format_version", &["1", "2", "0", "-1", "one"]),
        ("feature_kind", &["", "pixels", "vgg16:conv3_3", "\u{0}"]),
        ("user.dataset", &["", "ffff"]),
    ];
    fuzz_safetensors_saving_again(
        "DatasetFeatures::load",
        "features-roundtrip",
        &originals,
        KEYS,
        |p| DatasetFeatures::load(p),
        exercise_features,
    );
}

/// Use features that loaded: every frame reads, a standardizer fits, and they save and load
/// back equal (same storage type).
fn exercise_features(f: &DatasetFeatures, dir: &Path) {
    let plane = f.channels * f.height * f.width;
    let n = f.n_frames();
    assert!(n > 0 && n * plane == f.data.len(), "{f:?}");
    assert!(f.data.first_non_finite().is_none());
    for i in [0, n / 2, n - 1] {
        assert_eq!(f.frame(i).shape(), (f.channels, f.height, f.width));
    }
    let _ = Standardizer::fit((0..n).map(|i| f.frame(i)));
    let p = dir.join("again.safetensors");
    f.save(&p, &BTreeMap::new()).unwrap();
    assert_eq!(&DatasetFeatures::load(&p).unwrap(), f);
}

/// Training parameters of the checkpoint originals: 8x8 features, 2 levels, 4 iterations.
fn checkpoint_params() -> TrainParams {
    TrainParams {
        iterations: 4,
        batch_size: 4,
        val_fraction: 0.0,
        levels: 2,
        quiet: true,
        ..TrainParams::default()
    }
}

/// The checkpoints a training run writes (`TrainCheckpoint::save(path, tag)`), taken after 2
/// of 4 iterations of a locally connected (n_f = 1) and a fully connected model.
#[test]
fn train_checkpoint_load_never_panics() {
    let ds = small_dataset(true);
    let variants = [Variant::LocallyConnected, Variant::FullyConnected];
    let originals = saved_files("checkpoint-originals", variants, |variant, p| {
        let mut taken = Vec::new();
        let mut save = |c: &TrainCheckpoint| -> vs_dynamics::Result<()> {
            taken.push(c.clone());
            Ok(())
        };
        let ckpt = TrainCheckpoints {
            resume: None,
            every: 2,
            save: Some(&mut save),
        };
        vs_dynamics::train::train_from_dataset_checkpointed(
            &ds,
            &checkpoint_params(),
            variant,
            1,
            ckpt,
        )
        .unwrap();
        assert_eq!(taken.len(), 1);
        taken[0].save(p, &format!("model-{variant:?}")).unwrap();
    });
    const KEYS: &[(&str, &[&str])] = &[
        (
            "format",
            &["vservo-train-checkpoint", "vservo.dynamics_model", ""],
        ),
        ("format_version", &["1", "2", "0", "-1", "4294967296"]),
        (
            "iteration",
            &[
                "0",
                "2",
                "4",
                "5",
                "-1",
                "1e3",
                "18446744073709551615",
                "18446744073709551616",
            ],
        ),
        (
            "rng_word_pos",
            &[
                "0",
                "7",
                "18446744073709551616",
                "340282366920938463463374607431768211455",
                "340282366920938463463374607431768211456",
                "-3",
            ],
        ),
        (
            "levels",
            &[
                // the two originals' levels (LC n_f = 1, FC), swapped, cut, extended, broken
                "[[8,8,960,960],[4,4,240,240]]",
                "[[8,8,61440,960],[4,4,3840,240]]",
                "[[8,8,61440,960],[4,4,240,240]]",
                "[[4,4,240,240],[8,8,960,960]]",
                "[[8,8,960,960]]",
                "[[8,8,960,960],[4,4,240,240],[2,2,60,60]]",
                "[]",
                "[[0,0,0,0],[0,0,0,0]]",
                "[[18446744073709551615,18446744073709551615,960,960],[4,4,240,240]]",
                "[[8,8,960],[4,4,240,240]]",
                "[[8,8,960,960,1],[4,4,240,240]]",
                "[[8,8,-960,960]]",
                "{}",
                "null",
            ],
        ),
        (
            "history",
            &[
                "[]",
                "[[0,0.5]]",
                "[[0,0.5],[0,0.25]]",
                "[[18446744073709551615,1.0]]",
                "[[0,1e308],[1,-1e308]]",
                "[[0,1e999]]",
                "[[0,NaN]]",
                "[[0]]",
                "[[-1,0.5]]",
                "{\"0\":0.5}",
            ],
        ),
        ("tag", &["", "model-x", "\u{0}"]),
    ];
    fuzz_safetensors_saving_again(
        "TrainCheckpoint::load",
        "checkpoint-roundtrip",
        &originals,
        KEYS,
        |p| TrainCheckpoint::load(p),
        |c, dir| exercise_checkpoint(c, &ds, dir),
    );
}

/// Use a checkpoint that loaded: it saves and loads back equal with its tag, and resuming
/// training from it (into both variants: at most one has its layout) ends or errs.
fn exercise_checkpoint((c, tag): &(TrainCheckpoint, String), ds: &DynamicsDataset, dir: &Path) {
    assert_eq!(c.weights.len(), c.adam_m.len());
    assert_eq!(c.weights.len(), c.adam_v.len());
    let p = dir.join("again.safetensors");
    c.save(&p, tag).unwrap();
    assert_eq!(
        &TrainCheckpoint::load(&p).unwrap(),
        &(c.clone(), tag.clone())
    );
    for variant in [Variant::LocallyConnected, Variant::FullyConnected] {
        let ckpt = TrainCheckpoints {
            resume: Some(c.clone()),
            every: 0,
            save: None,
        };
        let _ = vs_dynamics::train::train_from_dataset_checkpointed(
            ds,
            &checkpoint_params(),
            variant,
            1,
            ckpt,
        );
    }
}

/// JSON values shaped like a theta, with every field liable to be wrong.
fn theta_like_json() -> impl Strategy<Value = Value> {
    let number = prop_oneof![
        4 => (0.0f64..10.0).prop_map(Value::from),
        1 => any::<f64>().prop_map(|x| serde_json::Number::from_f64(x).map_or(Value::Null, Value::from)),
        1 => Just(Value::from(-0.5)),
        1 => Just(Value::from(-1e-300)),
        1 => Just(Value::from(0)),
        1 => any::<i64>().prop_map(Value::from),
        1 => interesting_value(),
    ];
    let list =
        |n: std::ops::Range<usize>| prop::collection::vec(number.clone(), n).prop_map(Value::from);
    let w = prop_oneof![8 => list(0..12), 1 => interesting_value()];
    let lambda = prop_oneof![8 => list(4..5), 2 => list(0..7), 1 => interesting_value()];
    (w, lambda, any::<u8>()).prop_map(|(w, lambda, shape)| {
        let mut o = serde_json::Map::new();
        if shape & 1 == 0 {
            o.insert("w".into(), w);
        }
        if shape & 2 == 0 {
            o.insert("lambda".into(), lambda);
        }
        if shape & 4 != 0 {
            o.insert("extra".into(), Value::from(1));
        }
        if shape & 8 != 0 {
            Value::Array(vec![Value::Object(o)])
        } else {
            Value::Object(o)
        }
    })
}

/// Theta text: generated JSON, a valid theta's JSON mutated byte-wise, or arbitrary text.
fn theta_text() -> impl Strategy<Value = (String, bool)> {
    let valid = serde_json::to_string_pretty(&Theta {
        w: vec![0.5, 1.25, 0.0, 3.0],
        lambda: [1.0, 0.25, 0.0, 2.0],
    })
    .unwrap();
    let v1 = valid.clone();
    let v2 = valid.clone();
    let valid_theta = (
        prop::collection::vec(0.0f64..5.0, 1..10),
        prop::array::uniform4(0.0f64..5.0),
    )
        .prop_map(|(w, lambda)| (serde_json::to_string(&Theta { w, lambda }).unwrap(), false));
    prop_oneof![
        2 => valid_theta,
        4 => theta_like_json().prop_map(|v| (v.to_string(), false)),
        2 => any::<Index>().prop_map(move |i| (v1[..i.index(v1.len())].to_string(), true)),
        2 => prop::collection::vec((any::<Index>(), any::<u8>()), 1..4).prop_map(move |edits| {
            let mut b = v2.clone().into_bytes();
            for (i, x) in edits {
                let k = i.index(b.len());
                b[k] = x;
            }
            (String::from_utf8_lossy(&b).into_owned(), false)
        }),
        1 => "\\PC{0,40}".prop_map(|s| (s, false)),
    ]
}

#[test]
fn theta_json_loader_never_panics_and_accepts_only_valid_thetas() {
    let dir = scratch("theta");
    let p = dir.join("input-theta.json");
    let tried = AtomicUsize::new(0);
    let accepted = AtomicUsize::new(0);
    let result = runner().run(&theta_text(), |(text, truncated)| {
        tried.fetch_add(2, Ordering::Relaxed); // the string loader and the file loader
        let parsed = no_panic("Theta::from_json_str", || Theta::from_json_str(&text))?;
        std::fs::write(&p, &text).unwrap();
        let loaded = no_panic("Theta::load", || Theta::load(&p))?;
        match (&parsed, &loaded) {
            (Ok(a), Ok(b)) => {
                prop_assert_eq!(a, b);
                prop_assert!(!truncated, "a truncated theta was accepted: {:?}", text);
                prop_assert!(!a.w.is_empty());
                prop_assert!(a.validate(a.w.len()).is_ok());
                prop_assert!(a.to_vec().iter().all(|x| x.is_finite() && *x >= 0.0));
                // what loads saves and loads back unchanged
                a.save(&p).unwrap();
                prop_assert_eq!(&Theta::load(&p).unwrap(), a);
                accepted.fetch_add(1, Ordering::Relaxed);
            }
            (Err(_), Err(e)) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("input-theta.json"), "no file name in: {}", msg);
            }
            _ => prop_assert!(false, "string and file loaders disagree on {:?}", text),
        }
        Ok(())
    });
    let summary = format!(
        "fuzz Theta::from_json_str + Theta::load: {} inputs tried ({} accepted)",
        tried.load(Ordering::Relaxed),
        accepted.load(Ordering::Relaxed)
    );
    finish(&dir, &summary, "theta loader", result);
}

// ---------------------------------------------------------------------------------------------
// Saving: never a partial file

#[test]
fn readers_never_see_a_partial_file_while_saves_replace_it() {
    let dir = scratch("atomic");
    let a = pixel_model(Variant::LocallyConnected);
    let mut b = a.clone();
    b.dynamics.levels[0].w.iter_mut().for_each(|w| *w *= -1.0);
    b.feature_kind = "pixels-b".into();
    let p = dir.join("model.safetensors");
    a.save(&p).unwrap();
    let (da, db) = (small_dataset(false), small_dataset(true));
    let q = dir.join("data.safetensors");
    da.save(&q).unwrap();
    let (ta, tb) = (Theta::ones(9), Theta::ones(3));
    let r = dir.join("theta.json");
    ta.save(&r).unwrap();
    let saves = 40;
    let reads = AtomicUsize::new(0);
    std::thread::scope(|s| {
        let writer = s.spawn(|| {
            for i in 0..saves {
                let even = i % 2 == 0;
                (if even { &b } else { &a }).save(&p).unwrap();
                (if even { &db } else { &da }).save(&q).unwrap();
                (if even { &tb } else { &ta }).save(&r).unwrap();
            }
        });
        while !writer.is_finished() {
            let m = ModelFile::load(&p).expect("a reader saw a partial model file");
            assert!(m == a || m == b);
            let d = DynamicsDataset::load(&q).expect("a reader saw a partial data set");
            assert!(d == da || d == db);
            let t = Theta::load(&r).expect("a reader saw a partial theta file");
            assert!(t == ta || t == tb);
            reads.fetch_add(1, Ordering::Relaxed);
        }
        writer.join().unwrap();
    });
    eprintln!(
        "atomic saves: {} reads of each file during {saves} saves",
        reads.load(Ordering::Relaxed)
    );
    assert!(reads.load(Ordering::Relaxed) > 0);
    remove_scratch(&dir);
}

#[test]
fn failed_saves_leave_the_previous_file_and_no_temporary() {
    let dir = scratch("failed-saves");
    let good = pixel_model(Variant::LocallyConnected);
    let p = dir.join("model.safetensors");
    good.save(&p).unwrap();
    let before = std::fs::read(&p).unwrap();
    // Refused models: a NaN weight, a non-pyramid layout, a wrong buffer length.
    let mut nan = good.clone();
    nan.dynamics.levels[1].w[3] = f32::NAN;
    let mut levels = good.clone();
    levels.dynamics.levels[1].height = 8;
    let mut short = good.clone();
    short.dynamics.levels[2].b.pop();
    for bad in [&nan, &levels, &short] {
        assert!(bad.save(&p).is_err());
        assert_eq!(std::fs::read(&p).unwrap(), before);
    }
    let mut ds = small_dataset(false);
    let q = dir.join("data.safetensors");
    ds.save(&q).unwrap();
    let ds_before = std::fs::read(&q).unwrap();
    ds.actions[1] = f32::NAN;
    assert!(ds.save(&q).is_err());
    assert_eq!(std::fs::read(&q).unwrap(), ds_before);
    // Targets that cannot be written: a missing directory, a path that is a directory.
    let missing = dir.join("no-such-dir");
    assert!(good.save(missing.join("m.safetensors")).is_err());
    assert!(small_dataset(false)
        .save(missing.join("d.safetensors"))
        .is_err());
    assert!(Theta::ones(3).save(missing.join("t.json")).is_err());
    assert!(!missing.exists());
    let sub = dir.join("a-directory");
    std::fs::create_dir_all(&sub).unwrap();
    assert!(good.save(&sub).is_err());
    assert!(small_dataset(false).save(&sub).is_err());
    assert!(Theta::ones(3).save(&sub).is_err());
    assert!(sub.is_dir());
    remove_scratch(&dir);
}

/// Mutated in-memory models: `save` either refuses them (and writes nothing) or writes a file
/// that loads back equal.
#[test]
fn save_writes_only_what_load_accepts() {
    let dir = scratch("save-props");
    let base = pixel_model(Variant::LocallyConnected);
    let tried = AtomicUsize::new(0);
    let strategy = (
        0usize..3,
        any::<Index>(),
        prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(-0.0f32),
            Just(1e30f32),
            any::<f32>()
        ],
        prop::collection::vec((1usize..40, 1usize..40), 1..4),
        any::<u8>(),
    );
    let result = runner().run(&strategy, |(l, at, value, sizes, which)| {
        tried.fetch_add(1, Ordering::Relaxed);
        let mut m = base.clone();
        match which % 3 {
            0 => {
                let w = &mut m.dynamics.levels[l].w;
                let k = at.index(w.len());
                w[k] = value;
            }
            1 => {
                for (lvl, &(h, w)) in m.dynamics.levels.iter_mut().zip(&sizes) {
                    (lvl.height, lvl.width) = (h, w);
                }
            }
            _ => {
                if let Some(s) = m.standardizer.as_mut() {
                    s.std[l] = value;
                }
            }
        }
        let p = dir.join(format!("m{}.safetensors", tried.load(Ordering::Relaxed)));
        match no_panic("ModelFile::save", || m.save(&p))? {
            Ok(()) => prop_assert_eq!(ModelFile::load(&p).unwrap(), m),
            Err(_) => prop_assert!(!p.exists(), "a refused save left {}", p.display()),
        }
        std::fs::remove_file(&p).ok();
        Ok(())
    });
    assert!(temporaries(&dir).is_empty());
    let summary = format!(
        "fuzz ModelFile::save: {} models tried",
        tried.load(Ordering::Relaxed)
    );
    finish(&dir, &summary, "save", result);
}

/// The end of a fuzz run: print its `summary`, remove its scratch directory `dir`, and fail
/// (the message starting with `what`) where the runner found a failing case.
fn finish(dir: &Path, summary: &str, what: &str, result: Result<(), impl std::fmt::Display>) {
    eprintln!("{summary}");
    std::fs::remove_dir_all(dir).ok();
    if let Err(e) = result {
        panic!("{what}: {e}");
    }
}

/// The files `save` writes for each of `items` in turn (to a path in the scratch directory
/// `name`, removed afterwards), read back: the originals of a fuzz test.
fn saved_files<T, const N: usize>(
    name: &str,
    items: [T; N],
    mut save: impl FnMut(T, &Path),
) -> Vec<Vec<u8>> {
    let dir = scratch(name);
    let p = dir.join("original.safetensors");
    let files = items
        .into_iter()
        .map(|x| {
            save(x, &p);
            std::fs::read(&p).unwrap()
        })
        .collect();
    std::fs::remove_dir_all(&dir).ok();
    files
}

/// A fresh scratch directory of this fuzz target.
fn scratch(name: &str) -> PathBuf {
    vs_testkit::scratch("vs-dynamics-fuzz", name)
}
