//! Fuzzing of the vs-fqi loaders (issue 11): the run config TOML as `fqi --config FILE`
//! reads it ([`RunConfig::from_toml_over`] onto the default run, then
//! [`RunConfig::validate`]), and the checkpoint JSON files of a run directory
//! ([`vs_experiment::resume`]: `run.json` through [`RunDir::reopen`], `learn-fqi.json`,
//! `learn-cem.json`, `method-<m>.json` and `train-report.json` through [`RunDir::load_json`]
//! and [`RunDir::load_json_or_restart`]).
//!
//! The promise checked: every input gives an error (for the config, the one line the binary
//! prints with exit status 2; for a checkpoint, an error that names the file) or a value that
//! is usable — never a panic (nor a hang: a watchdog aborts a case that runs over a minute):
//!
//! * a config that loads and validates round-trips through `config.toml` unchanged, keys the
//!   cache and yields the protocol's episode schedules; every other case also runs the `fqi`
//!   binary on the file (with an `--out` it cannot create, so no work starts), which must exit
//!   2 exactly when the in-process loader refuses the file, else 1;
//! * an FQI or CEM checkpoint that loads resumes its run (on the synthetic world) to the end
//!   or to an error; a run state that loads validates or errs; a truncated JSON file is always
//!   an error. (A truncated config is not: every key has a default, so a config cut at a line
//!   end is a shorter valid config; it is only checked not to panic.)
//!
//! Inputs: the config files as written (`toml::to_string_pretty` of the default config, as a
//! run directory's `config.toml`; the compact form; sparse hand-written configs) with 1 to 3
//! edits each: bit flips, byte changes, truncation, lines deleted or duplicated, values
//! replaced by others of their type (out of range, NaN / inf, huge, tiny) or by wrong-type
//! and malformed literals, unknown and misplaced keys, table headers renamed; the checkpoint
//! JSON with 1 to 4 edits: byte edits and structured ones (any node replaced by another JSON value or by a raw literal such as `1e999` or
//! `340282366920938463463374607431768211456`, keys dropped or added, arrays grown or cut).
//!
//! The default run is short (`VSERVO_FUZZ_CASES`, default 300 generated cases per loader);
//! `VSERVO_FUZZ_CASES=20000 cargo test --release -p vs-cli --test fuzz_config -- --nocapture`
//! is a long run, `VSERVO_FUZZ_SEED` picks another deterministic seed. Each test prints how
//! many inputs it fed to its loader.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;
use serde_json::Value;

mod common;
use vs_dynamics::train::TrainReport;
use vs_dynamics::Theta;
use vs_experiment::artifacts::cache_paths;
use vs_experiment::pipeline::{Method, MethodResult, RunConfig};
use vs_experiment::report::CurvePoint;
use vs_experiment::resume::{RunDir, RunState, RUN_STATE};
use vs_fqi::cem::{Cem, CemCheckpoint, CemParams};
use vs_fqi::fqi::{Fqi, FqiCheckpoint, FqiParams};
use vs_fqi::rollout::{RolloutSource, SyntheticParams, SyntheticSource};
use vs_fqi::Checkpoints;
use vs_protocol::{EvalStats, Progress, Seeds};
use vs_testkit::{fuzz_cases as cases, fuzz_runner as runner, json, no_panic};

// ---------------------------------------------------------------------------------------------
// Harness (vs-testkit)

/// Aborts the process, naming the input, when one case runs longer than a minute (a hang
/// is a failure proptest cannot see).
struct Watchdog {
    /// When the current case started (seconds since the first watchdog, plus 1); 0: idle,
    /// `u64::MAX`: stopped.
    started: Arc<AtomicU64>,
    input: Arc<Mutex<String>>,
}

fn now_s() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_secs() + 1
}

impl Watchdog {
    fn new(name: &str) -> Self {
        let name = name.to_owned();
        let started = Arc::new(AtomicU64::new(0));
        let input = Arc::new(Mutex::new(String::new()));
        let (s, i) = (started.clone(), input.clone());
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_secs(1));
            match s.load(Ordering::Relaxed) {
                u64::MAX => return,
                0 => {}
                at if now_s().saturating_sub(at) > 60 => {
                    eprintln!(
                        "{name}: one input ran for over 60 s (a hang):\n{}",
                        i.lock().unwrap()
                    );
                    std::process::abort();
                }
                _ => {}
            }
        });
        Self { started, input }
    }

    /// A case starts on `input`.
    fn case(&self, input: impl FnOnce() -> String) {
        *self.input.lock().unwrap() = input();
        self.started.store(now_s(), Ordering::Relaxed);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.started.store(u64::MAX, Ordering::Relaxed);
    }
}

// ---------------------------------------------------------------------------------------------
// The run config TOML

// Sparse configs as people write them (the reliability tests' tiny config, and one with
// the optional keys set; `feature_weights` only goes with torch extractors).
use common::TINY;

const FULL_OPTIONS: &str = r#"features = "pixels"
torch_threads = 2
feature_dtype = "f16"
dynamics = "fully_connected"
n_f = 1
methods = ["fqi", "cem"]
n_test = 100

[task]
car_speed = 2.5
lane_offset = [2.0, 6.0]

[fqi.qp]
max_iter = 50

[data.policy]
height = [12.0, 18.0]
tightness = 1.0

[train]
levels = 6
val_fraction = 0.0
"#;

fn base_configs() -> Vec<String> {
    let d = RunConfig::default();
    vec![
        toml::to_string_pretty(&d).unwrap(),
        toml::to_string(&d).unwrap(),
        TINY.to_string(),
        FULL_OPTIONS.to_string(),
    ]
}

/// One change to a config file.
#[derive(Clone, Debug)]
enum TomlEdit {
    Truncate(Index),
    FlipBit(Index, u8),
    SetByte(Index, u8),
    InsertByte(Index, u8),
    DeleteLine(Index),
    DuplicateLine(Index),
    /// Replace the value of the k-th `key = value` line.
    Value(Index, String),
    /// Replace the value of the k-th `key = value` line by one of its own type: an integer
    /// by another (0, out of range, huge), a float by NaN / inf / 0 / -1 / huge / tiny, a
    /// string, a bool, an array of two floats...
    SameType(Index, Index),
    /// Add `key = value` under the k-th table header (0: at the top).
    AddKey(Index, &'static str, String),
    /// Replace the k-th table header.
    Header(Index, &'static str),
}

fn toml_literal() -> impl Strategy<Value = String> {
    let fixed: &[&str] = &[
        "0",
        "-1",
        "1",
        "2",
        "3",
        "4",
        "31",
        "100",
        "101",
        "801",
        "1000",
        "1001",
        "1025",
        "65537",
        "100001",
        "4294967296",
        "9223372036854775807",
        "-9223372036854775808",
        "99999999999999999999",
        "nan",
        "+nan",
        "-nan",
        "inf",
        "+inf",
        "-inf",
        "1e308",
        "-1e308",
        "1e999",
        "0.0",
        "-0.0",
        "5e-324",
        "1e-300",
        "0.5",
        "0.999999999",
        "1.0",
        "1.5",
        "30.0",
        "30.000001",
        "0x7fffffffffffffff",
        "0o777",
        "0b11",
        "1_000",
        "01",
        "1.",
        ".5",
        "\"\"",
        "\"pixels\"",
        "\"onnx:/nonexistent/model.onnx\"",
        "\"vgg16:conv9_9\"",
        "\"fqi\"",
        "\"locally_connected\"",
        "\"fully_connected\"",
        "\"f16\"",
        "\"f64\"",
        "\"Clip\"",
        "\"Exact\"",
        "\"novel\"",
        "\"WorkingSet\"",
        "\"mkl\"",
        "'raw'",
        "\"\"\"multi\nline\"\"\"",
        "\"\\u0000\"",
        "\"\\uD800\"",
        "true",
        "false",
        "[]",
        "[1, 2]",
        "[2.0, 1.0]",
        "[nan, 1.0]",
        "[1.0, 2.0, 3.0]",
        "[\"fqi\", \"fqi\"]",
        "[\"zero\", \"sgd\"]",
        "[[1]]",
        "[1, \"a\"]",
        "{}",
        "{ a = 1 }",
        "{ nx = 1 }",
        "1979-05-27T07:32:00Z",
        "07:32:00",
        "",
        "=",
        "[",
    ];
    prop_oneof![
        6 => prop::sample::select(fixed).prop_map(str::to_string),
        1 => any::<i64>().prop_map(|v| v.to_string()),
        1 => (0i64..2000).prop_map(|v| v.to_string()),
        1 => any::<f64>().prop_map(|v| {
            if v.is_nan() {
                "nan".into()
            } else if v.is_infinite() {
                if v > 0.0 { "inf".into() } else { "-inf".into() }
            } else {
                format!("{v:e}")
            }
        }),
        1 => (-10.0f64..100.0).prop_map(|v| format!("{v:?}")),
        1 => "[a-z_:@0-9]{0,12}".prop_map(|s| format!("{s:?}")),
    ]
}

/// Keys to add: misspelt, unknown, or real keys in the wrong table (or twice in one).
const ADDED_KEYS: &[&str] = &[
    "n_tset",
    "gama",
    "sampling_iter",
    "zzz",
    "n_test",
    "horizon",
    "gamma",
    "seed",
    "iterations",
    "levels",
    "qp",
    "task",
    "features",
    "\"quoted key\"",
    "a.b",
    "fqi.gamma",
];

const HEADERS: &[&str] = &[
    "[fqi]",
    "[fqi.qp]",
    "[task]",
    "[task.city]",
    "[task.city.roads]",
    "[data.policy]",
    "[train]",
    "[cem]",
    "[nope]",
    "[fqi.nope]",
    "[[fqi]]",
    "[task",
    "[]",
    "[n_test]",
];

fn toml_edit() -> impl Strategy<Value = TomlEdit> {
    prop_oneof![
        1 => any::<Index>().prop_map(TomlEdit::Truncate),
        2 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| TomlEdit::FlipBit(i, b)),
        1 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| TomlEdit::SetByte(i, b)),
        1 => (
            any::<Index>(),
            prop::sample::select(&b"=[]{}\",.\n#'0-+e \\"[..])
        )
            .prop_map(|(i, b)| TomlEdit::InsertByte(i, b)),
        1 => any::<Index>().prop_map(TomlEdit::DeleteLine),
        1 => any::<Index>().prop_map(TomlEdit::DuplicateLine),
        4 => (any::<Index>(), toml_literal()).prop_map(|(i, v)| TomlEdit::Value(i, v)),
        10 => (any::<Index>(), any::<Index>()).prop_map(|(i, v)| TomlEdit::SameType(i, v)),
        2 => (any::<Index>(), prop::sample::select(ADDED_KEYS), toml_literal())
            .prop_map(|(i, k, v)| TomlEdit::AddKey(i, k, v)),
        1 => (any::<Index>(), prop::sample::select(HEADERS))
            .prop_map(|(i, h)| TomlEdit::Header(i, h)),
    ]
}

const INTS: &[&str] = &[
    "0",
    "1",
    "2",
    "3",
    "5",
    "6",
    "7",
    "31",
    "32",
    "100",
    "101",
    "799",
    "800",
    "801",
    "1000",
    "1001",
    "1024",
    "1025",
    "65536",
    "65537",
    "100000",
    "100001",
    "100000000",
    "100000001",
    "1099511627776",
    "9223372036854775807",
];
const FLOATS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "0.0",
    "-0.0",
    "-1.0",
    "1e308",
    "-1e308",
    "5e-324",
    "1e-300",
    "0.5",
    "0.999999999",
    "1.0",
    "1.000001",
    "30.0",
    "30.000001",
    "1e30",
    "3.5e38",
    "-3.5e38",
];
const STRINGS: &[&str] = &[
    "\"\"",
    "\"pixels\"",
    "\"fully_connected\"",
    "\"locally_connected\"",
    "\"f16\"",
    "\"f32\"",
    "\"train\"",
    "\"novel\"",
    "\"Clip\"",
    "\"Exact\"",
    "\"Full\"",
    "\"Unweighted\"",
    "\"WorkingSet\"",
    "\"Direct\"",
    "\"faer\"",
    "\"qdldl\"",
    "\"mkl\"",
];
const PAIRS: &[&str] = &[
    "[0.0, 0.0]",
    "[1.0, 1.0]",
    "[2.0, 1.0]",
    "[-1.0, 1.0]",
    "[0.0, 1e308]",
    "[nan, 1.0]",
    "[1.0, inf]",
    "[-inf, inf]",
    "[1e-300, 1e-300]",
];
const TRIPLES: &[&str] = &[
    "[0.0, 0.0, 0.0]",
    "[-1.0, 10.0, 10.0]",
    "[nan, 0.0, 0.0]",
    "[1e308, 1e308, 1e308]",
    "[inf, 1.0, 1.0]",
];
const METHOD_LISTS: &[&str] = &[
    "[]",
    "[\"fqi\"]",
    "[\"zero\", \"zero\"]",
    "[\"cem\", \"cem-unweighted\", \"unweighted\", \"zero\", \"fqi\"]",
    "[\"fqi\", \"cem\", \"fqi\"]",
];

/// A value of the type of `old` (a TOML value's text), picked by `i`.
fn same_type(old: &str, i: &Index) -> String {
    let old = old.trim();
    let list: &[&str] = if old.starts_with('"') {
        STRINGS
    } else if old == "true" || old == "false" {
        &["true", "false"]
    } else if old.starts_with("[\"") {
        METHOD_LISTS
    } else if old.starts_with('[') {
        match old.matches(',').count() {
            1 => PAIRS,
            _ => TRIPLES,
        }
    } else if old.parse::<i64>().is_ok() {
        INTS
    } else {
        FLOATS
    };
    list[i.index(list.len())].to_string()
}

fn is_header(line: &str) -> bool {
    line.trim_start().starts_with('[')
}

/// A `key = value` line (not inside a multi-line array).
fn is_key_value(line: &str) -> bool {
    let t = line.trim_start();
    !t.is_empty()
        && !is_header(t)
        && t.split('=').next().is_some_and(|k| {
            k.trim()
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
                && !k.trim().is_empty()
        })
        && t.contains('=')
}

fn apply_toml(original: &str, edits: &[TomlEdit]) -> Vec<u8> {
    let mut bytes = original.as_bytes().to_vec();
    for e in edits {
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let pick = |lines: &[String], f: fn(&str) -> bool, i: &Index| -> Option<usize> {
            let idx: Vec<usize> = (0..lines.len()).filter(|&k| f(&lines[k])).collect();
            (!idx.is_empty()).then(|| idx[i.index(idx.len())])
        };
        let mut relined = true;
        match e {
            TomlEdit::Truncate(i) => {
                vs_testkit::bytes::truncate(&mut bytes, i);
                relined = false;
            }
            TomlEdit::FlipBit(i, b) => {
                vs_testkit::bytes::flip_bit(&mut bytes, i, *b);
                relined = false;
            }
            TomlEdit::SetByte(i, v) => {
                vs_testkit::bytes::set_byte(&mut bytes, i, *v);
                relined = false;
            }
            TomlEdit::InsertByte(i, v) => {
                let k = i.index(bytes.len() + 1);
                bytes.insert(k, *v);
                relined = false;
            }
            TomlEdit::DeleteLine(i) => {
                if !lines.is_empty() {
                    lines.remove(i.index(lines.len()));
                }
            }
            TomlEdit::DuplicateLine(i) => {
                if !lines.is_empty() {
                    let k = i.index(lines.len());
                    lines.insert(k, lines[k].clone());
                }
            }
            TomlEdit::Value(i, v) => {
                if let Some(k) = pick(&lines, is_key_value, i) {
                    let key = lines[k].split('=').next().unwrap().to_string();
                    // A multi-line array's remaining lines go with its old value.
                    if lines[k].trim_end().ends_with('[') {
                        while k + 1 < lines.len() && !lines[k + 1].trim_start().starts_with(']') {
                            lines.remove(k + 1);
                        }
                        if k + 1 < lines.len() {
                            lines.remove(k + 1);
                        }
                    }
                    lines[k] = format!("{key}= {v}");
                }
            }
            TomlEdit::SameType(i, j) => {
                if let Some(k) = pick(&lines, is_key_value, i) {
                    let (key, old) = lines[k].split_once('=').unwrap();
                    let (key, mut old) = (key.to_string(), old.trim().to_string());
                    // A multi-line array: gather it into one line first.
                    if old == "[" {
                        while k + 1 < lines.len() {
                            let l = lines.remove(k + 1);
                            old.push_str(l.trim());
                            if l.trim_start().starts_with(']') {
                                break;
                            }
                        }
                        old = old.replace(",]", "]");
                    }
                    lines[k] = format!("{key}= {}", same_type(&old, j));
                }
            }
            TomlEdit::AddKey(i, key, v) => {
                let headers: Vec<usize> =
                    (0..lines.len()).filter(|&k| is_header(&lines[k])).collect();
                let at = match i.index(headers.len() + 1) {
                    0 => 0,
                    h => headers[h - 1] + 1,
                };
                lines.insert(at, format!("{key} = {v}"));
            }
            TomlEdit::Header(i, h) => {
                if let Some(k) = pick(&lines, is_header, i) {
                    lines[k] = h.to_string();
                }
            }
        }
        if relined {
            bytes = (lines.join("\n") + "\n").into_bytes();
        }
    }
    bytes
}

/// The config file `bytes` as `fqi --config` loads it: UTF-8, then TOML applied onto the
/// default run ([`RunConfig::from_toml_over`], the binary's own loader). Errors are the message.
fn load_config(bytes: &[u8]) -> Result<RunConfig, String> {
    let text = std::str::from_utf8(bytes).map_err(|e| e.to_string())?;
    RunConfig::from_toml(text).map_err(|e| e.to_string())
}

/// Use a config that validated: what a run does with it before any simulation.
fn exercise_config(cfg: &RunConfig) -> Result<(), TestCaseError> {
    let text = toml::to_string_pretty(cfg).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let back: RunConfig = toml::from_str(&text)
        .map_err(|e| TestCaseError::fail(format!("config.toml does not load back: {e}")))?;
    prop_assert_eq!(&back, cfg, "config.toml round trip:\n{}", text);
    prop_assert!(back.validate().is_ok());
    let _ = cfg.dtype();
    let paths = cache_paths(cfg, "pixels", Path::new("cache"))
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert!(paths.data != paths.model);
    let train = Seeds::training_schedule(
        cfg.fqi.sampling.state_offset,
        cfg.fqi.sampling_iters,
        cfg.fqi.rollouts_per_iter,
    )
    .map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(train.len(), cfg.fqi.sampling_iters);
    let cem = Seeds::cem_schedule(cfg.cem.iterations, cfg.cem.rollouts_per_candidate)
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(cem.len(), cfg.cem.iterations);
    Ok(())
}

#[test]
fn run_config_toml_never_panics() {
    let dir = scratch("config");
    // `--out` below a regular file: a config that passes every check fails creating the run
    // directory, or opening its torch extractor with no Python (exit status 1), before any work.
    let blocker = dir.join("a-file");
    std::fs::write(&blocker, "").unwrap();
    let bases = base_configs();
    for b in &bases {
        let cfg = load_config(b.as_bytes()).unwrap();
        cfg.validate().unwrap();
    }
    let watchdog = Watchdog::new("run config");
    let tried = AtomicUsize::new(0);
    let (parsed, valid, bin_runs) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicUsize::new(0),
    );
    let strategy = (
        prop::sample::select((0..bases.len()).collect::<Vec<_>>()),
        prop::collection::vec(toml_edit(), 1..=3),
    );
    let result = runner().run(&strategy, |(k, edits)| {
        let bytes = apply_toml(&bases[k], &edits);
        watchdog.case(|| String::from_utf8_lossy(&bytes).into_owned());
        let n = tried.fetch_add(1, Ordering::Relaxed);
        let accepted = match no_panic("loading the config", || load_config(&bytes))? {
            Ok(cfg) => match no_panic("RunConfig::validate", || {
                parsed.fetch_add(1, Ordering::Relaxed);
                cfg.validate()
            })? {
                Ok(()) => {
                    no_panic("using the config", || exercise_config(&cfg))??;
                    valid.fetch_add(1, Ordering::Relaxed);
                    true
                }
                Err(e) => {
                    let line = e.to_string();
                    prop_assert!(
                        !line.contains('\n') && !e.key.is_empty() && !e.valid.is_empty(),
                        "not a one-line error naming a key: {:?}",
                        line
                    );
                    false
                }
            },
            Err(_) => false,
        };
        if n.is_multiple_of(2) {
            bin_runs.fetch_add(1, Ordering::Relaxed);
            let p = dir.join("input.toml");
            std::fs::write(&p, &bytes).unwrap();
            let out = Command::new(env!("CARGO_BIN_EXE_fqi"))
                .arg("--quiet")
                .arg("--config")
                .arg(&p)
                .arg("--out")
                .arg(blocker.join("run"))
                .arg("--cache")
                .arg(blocker.join("cache"))
                // What is tested here is the binary's handling of the config, not the torch
                // sidecar: with no interpreter, a config that names a torch extractor fails
                // opening it (exit 1, as for the run directory) instead of starting Python and
                // torch for each such input (a second each, most of this test's time).
                .env("VSERVO_PYTHON", "/nonexistent/vservo-fuzz/python")
                .env("RUST_BACKTRACE", "0")
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            prop_assert!(
                !err.contains("panicked"),
                "fqi --config panicked on:\n{}\n{}",
                String::from_utf8_lossy(&bytes),
                err
            );
            let want = if accepted { 1 } else { 2 };
            prop_assert_eq!(
                out.status.code(),
                Some(want),
                "fqi --config on:\n{}\nsaid: {}",
                String::from_utf8_lossy(&bytes),
                err
            );
            if want == 2 {
                let lines = err.lines().filter(|l| !l.trim().is_empty()).count();
                prop_assert_eq!(lines, 1, "not one line: {}", err);
            }
        }
        Ok(())
    });
    eprintln!(
        "fuzz run config TOML: {} inputs tried ({} loaded, {} of them validated; {} also through the fqi binary)",
        tried.load(Ordering::Relaxed),
        parsed.load(Ordering::Relaxed),
        valid.load(Ordering::Relaxed),
        bin_runs.load(Ordering::Relaxed)
    );
    std::fs::remove_dir_all(&dir).ok();
    if let Err(e) = result {
        panic!("run config: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// Checkpoint JSON files

fn json_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        3 => prop_oneof![
            Just(0u64),
            Just(1),
            Just(2),
            Just(3),
            Just(12),
            Just(13),
            Just(100),
            Just(1 << 31),
            Just(u32::MAX as u64),
            Just(1 << 53),
            Just(i64::MAX as u64),
            Just(u64::MAX)
        ]
        .prop_map(Value::from),
        1 => any::<i64>().prop_map(Value::from),
        2 => prop_oneof![
            Just(-1.0f64),
            Just(-0.0),
            Just(0.5),
            Just(1.5),
            Just(-1e300),
            Just(1e300),
            Just(f64::MAX),
            Just(f64::MIN),
            Just(f64::MIN_POSITIVE),
            Just(5e-324),
            Just(-5e-324)
        ]
        .prop_map(Value::from),
        1 => any::<f64>().prop_map(|x| serde_json::Number::from_f64(x).map_or(Value::Null, Value::from)),
        1 => Just(Value::Null),
        1 => any::<bool>().prop_map(Value::from),
        1 => prop_oneof![
            Just(""),
            Just("fqi"),
            Just("zero"),
            Just("cem"),
            Just("Clip"),
            Just("Exact"),
            Just("pixels"),
            Just("NaN"),
            Just("1")
        ]
        .prop_map(Value::from),
        1 => Just(serde_json::json!([])),
        1 => Just(serde_json::json!({})),
        1 => Just(serde_json::json!([1.0, 2.0, 3.0, 4.0])),
        1 => Just(serde_json::json!({"w": [1.0], "lambda": [1.0, 1.0, 1.0, 1.0]})),
        1 => Just(serde_json::json!({"mean": 1.0, "stderr": 0.0, "costs": []})),
    ]
}

const ADDED_MEMBERS: &[&str] = &["extra", "theta", "history", "w", "mean", "", "__proto__"];

/// Feed mutated versions of `originals` to `load` (which reads the file at `path`) and check
/// the promise; `exercise` uses what loaded.
fn fuzz_json<T>(
    name: &str,
    originals: &[String],
    path: &Path,
    load: impl Fn() -> anyhow::Result<T>,
    exercise: impl Fn(&T) -> Result<(), TestCaseError>,
) {
    let watchdog = Watchdog::new(name);
    let file = path.file_name().unwrap().to_string_lossy().into_owned();
    let tried = AtomicUsize::new(0);
    let loaded = AtomicUsize::new(0);
    let check = |bytes: &[u8], truncated: bool| -> Result<(), TestCaseError> {
        watchdog.case(|| String::from_utf8_lossy(bytes).into_owned());
        std::fs::write(path, bytes).unwrap();
        tried.fetch_add(1, Ordering::Relaxed);
        match no_panic(&format!("{name} on {} bytes", bytes.len()), &load)? {
            Ok(v) => {
                prop_assert!(!truncated, "{} accepted a truncated file", name);
                loaded.fetch_add(1, Ordering::Relaxed);
                no_panic(&format!("using what {name} returned"), || exercise(&v))??;
            }
            Err(e) => {
                let msg = format!("{e:#}");
                prop_assert!(
                    msg.contains(&file),
                    "the error does not name {}: {}",
                    file,
                    msg
                );
            }
        }
        Ok(())
    };
    // Systematic: every truncation of each original (they are small).
    for orig in originals {
        let b = orig.as_bytes();
        let stride = (b.len() / 200).max(1);
        for len in (0..b.len()).step_by(stride).chain([b.len() - 1]) {
            if let Err(e) = check(&b[..len], true) {
                panic!("{name}: truncation to {len} bytes: {e}");
            }
        }
    }
    let strategy = (
        prop::sample::select((0..originals.len()).collect::<Vec<_>>()),
        prop::collection::vec(json::edits(json_value().boxed(), ADDED_MEMBERS), 1..=4),
    );
    let result = runner().run(&strategy, |(k, edits)| {
        let (bytes, truncated) = json::apply(&originals[k], &edits);
        check(&bytes, truncated)
    });
    eprintln!(
        "fuzz {name}: {} inputs tried ({} generated cases, {} of them still loadable)",
        tried.load(Ordering::Relaxed),
        cases(),
        loaded.load(Ordering::Relaxed)
    );
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
}

fn run_state() -> RunState {
    let cfg: RunConfig = toml::from_str(TINY).unwrap();
    RunState {
        requested: cfg,
        cache: "runs/cache".into(),
        kind: "pixels".into(),
        fingerprint: "pixels".into(),
    }
}

#[test]
fn run_state_json_never_panics() {
    let root = scratch("run-state");
    drop(RunDir::start(&root, &run_state()).unwrap());
    let path = root.join("checkpoints").join(RUN_STATE);
    let originals = vec![
        std::fs::read_to_string(&path).unwrap(),
        serde_json::to_string(&RunState {
            requested: RunConfig::default(),
            ..run_state()
        })
        .unwrap(),
    ];
    fuzz_json(
        "RunDir::reopen (run.json)",
        &originals,
        &path,
        || RunDir::reopen(&root).map(|(_dir, state)| state),
        |state| {
            // What `fqi --resume` does next: validate the config the run started with.
            let _ = state.requested.validate();
            Ok(())
        },
    );
    std::fs::remove_dir_all(&root).ok();
}

/// The synthetic world and the small FQI / CEM runs whose checkpoints are fuzzed.
fn world() -> SyntheticSource {
    SyntheticSource::new(SyntheticParams {
        horizon: 8,
        ..SyntheticParams::default()
    })
    .unwrap()
}

fn fqi_params() -> FqiParams {
    FqiParams {
        sampling_iters: 2,
        rollouts_per_iter: 2,
        fqi_iters: 2,
        ..FqiParams::default()
    }
}

fn cem_params() -> CemParams {
    CemParams {
        iterations: 2,
        population_factor: 2,
        rollouts_per_candidate: 1,
        ..CemParams::default()
    }
}

/// A run directory for the checkpoint files (`RunDir::load_json` reads `checkpoints/NAME`).
fn checkpoint_dir(name: &str) -> (PathBuf, RunDir) {
    let root = scratch(name);
    let dir = RunDir::start(&root, &run_state()).unwrap();
    (root, dir)
}

/// `load_json` and `load_json_or_restart` of `name` must agree; the value of the first.
fn load_both<T: serde::de::DeserializeOwned + PartialEq + std::fmt::Debug>(
    dir: &RunDir,
    name: &str,
) -> anyhow::Result<T> {
    // load_json_or_restart prints a line for each file it ignores: check it on one refused
    // file in 16 only, to keep the output readable.
    static REFUSED: AtomicUsize = AtomicUsize::new(0);
    match dir.load_json::<T>(name) {
        Ok(Some(v)) => {
            let b = dir.load_json_or_restart::<T>(name);
            assert_eq!(
                b.as_ref(),
                Some(&v),
                "load_json and load_json_or_restart disagree"
            );
            Ok(v)
        }
        Ok(None) => panic!("{name} exists but load_json found nothing"),
        Err(e) => {
            if REFUSED.fetch_add(1, Ordering::Relaxed).is_multiple_of(16) {
                let b = dir.load_json_or_restart::<T>(name);
                assert!(
                    b.is_none(),
                    "load_json_or_restart accepted what load_json refused"
                );
            }
            Err(e)
        }
    }
}

/// Run a learner's protocol on the synthetic world, saving its checkpoints, then fuzz the
/// checkpoint file `name` (`RunDir::load_json`) and resume the run from whatever loads, as
/// `fqi --resume` does: the resumed run has `history_len` records and a valid best theta.
fn fuzz_learner_checkpoint<C, R>(
    name: &'static str,
    history_len: usize,
    run: impl Fn(&mut SyntheticSource, &Theta, Checkpoints<C>) -> Result<R, vs_fqi::FqiError>,
    summary: impl Fn(&R) -> (usize, &Theta),
) where
    C: serde::Serialize + serde::de::DeserializeOwned + PartialEq + Clone + std::fmt::Debug,
{
    let (root, dir) = checkpoint_dir(name.trim_end_matches(".json"));
    let mut src = world();
    let theta0 = Theta::ones(src.n_cl());
    let (first, saved) = Checkpoints::<C>::collect_json(|ckpt| run(&mut src, &theta0, ckpt));
    first.unwrap();
    assert_eq!(saved.len(), 2);
    let src = std::cell::RefCell::new(src);
    fuzz_json(
        &format!("RunDir::load_json ({name})"),
        &saved,
        &dir.path(name),
        || load_both::<C>(&dir, name),
        |cp| {
            let ckpt = Checkpoints {
                resume: Some(cp.clone()),
                save: None,
            };
            let mut s = src.borrow_mut();
            if let Ok(r) = run(&mut s, &theta0, ckpt) {
                let (len, best) = summary(&r);
                prop_assert_eq!(len, history_len);
                prop_assert!(best.validate(s.n_cl()).is_ok());
            }
            Ok(())
        },
    );
    drop(dir);
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn fqi_and_cem_checkpoint_json_never_panic() {
    fuzz_learner_checkpoint::<FqiCheckpoint, _>(
        "learn-fqi.json",
        fqi_params().sampling_iters + 1,
        |src, theta0, ckpt| {
            Fqi::run_protocol_checkpointed(src, &fqi_params(), theta0, Progress::Hidden, ckpt)
        },
        |r| (r.history.len(), &r.best_theta),
    );
    fuzz_learner_checkpoint::<CemCheckpoint, _>(
        "learn-cem.json",
        cem_params().iterations + 1,
        |src, theta0, ckpt| {
            Cem::run_protocol_checkpointed(src, &cem_params(), theta0, Progress::Hidden, ckpt)
        },
        |r| (r.history.len(), &r.best_theta),
    );
}

#[test]
fn method_result_and_train_report_json_never_panic() {
    let (root, dir) = checkpoint_dir("method-results");
    let stats = |c: Vec<f64>| EvalStats::from_costs(c).unwrap();
    let result = MethodResult {
        method: Method::Fqi,
        theta: Some(Theta {
            w: vec![0.5, 1.25, 0.0, 3.0],
            lambda: [1.0, 0.25, 0.0, 2.0],
        }),
        training_trajectories: 20,
        selection_trajectories: 30,
        fqi_history: None,
        imitation: None,
        train_cars: stats(vec![1.5, 2.25, 0.1 + 0.2]),
        novel_cars: stats(vec![4.0]),
        curve: vec![CurvePoint {
            iteration: 0,
            trajectories: 0,
            mean: 3.5,
            stderr: 0.25,
        }],
        seconds: 12.5,
        mode: Default::default(),
    };
    let name = "method-fqi.json";
    fuzz_json(
        "RunDir::load_json (method-fqi.json)",
        &[serde_json::to_string(&result).unwrap()],
        &dir.path(name),
        || {
            let v = dir.load_json::<MethodResult>(name)?.expect("present");
            Ok(v)
        },
        |r| {
            // The pipeline writes what it resumed into results.json again.
            let back: MethodResult =
                serde_json::from_str(&serde_json::to_string(r).unwrap()).unwrap();
            prop_assert_eq!(back.method, r.method);
            Ok(())
        },
    );
    let report = TrainReport {
        final_train_loss: 0.125,
        val_loss: Some(0.25),
        val_baseline_loss: None,
        iterations: 300,
        seconds: 1.5,
        history: vec![(0, 1.0 / 3.0), (100, 0.5), (299, 0.25)],
    };
    let name = "train-report.json";
    fuzz_json(
        "RunDir::load_json (train-report.json)",
        &[serde_json::to_string(&report).unwrap()],
        &dir.path(name),
        || load_both::<TrainReport>(&dir, name),
        |r| {
            // results.json holds it again.
            let back: TrainReport =
                serde_json::from_str(&serde_json::to_string(r).unwrap()).unwrap();
            prop_assert_eq!(&back, r);
            Ok(())
        },
    );
    drop(dir);
    std::fs::remove_dir_all(&root).ok();
}

/// A fresh scratch directory of this fuzz target.
fn scratch(name: &str) -> PathBuf {
    vs_testkit::scratch("vs-fqi-fuzz", name)
}
