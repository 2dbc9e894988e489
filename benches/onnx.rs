//! The native ONNX feature runtime against ONNX Runtime from Python and torch eager, on one
//! exported model and the same frames, at batch 1 and 16, in one run (issue 10, item 2).
//!
//! Rust: `vs_features::OnnxFeatures` with the tract backend and with the ort backend (ONNX
//! Runtime's library from the onnxruntime wheel of the venv). Python: a small server
//! (`benches/onnx_python.py`) running onnxruntime's Python API and the torch module the model
//! was exported from. This machine is shared and its load changes within seconds, so the
//! bench interleaves short slices of every (runtime, batch) over several rounds, rotating the
//! order, and reports medians per frame and each runtime's ratio to ONNX Runtime (Python) of
//! the same run; the goal is <= 1.5x.
//!
//! Run: `cargo bench --bench onnx` (needs the venv: `bash scripts/setup-python.sh`).
//! Environment: ONNX_BENCH_SPEC (default efficientnet-lite0:block3), ONNX_BENCH_LAYOUT
//! (nhwc-uint8 | nchw-float), ONNX_BENCH_ROUNDS (default 8), ONNX_BENCH_SLICE seconds per
//! slice (default 0.4), ONNX_BENCH_THREADS (default: available parallelism), VSERVO_PYTHON.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::FeatureMaps;
use vs_features::{find_onnxruntime, Backend, OnnxFeatures, OnnxOptions};

const BATCHES: [usize; 2] = [1, 16];

fn env_or(k: &str, d: &str) -> String {
    std::env::var(k)
        .ok()
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| d.to_string())
}

/// The repository's root: the bench package is its `benches/` folder.
fn repo_root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("VSERVO_PYTHON").filter(|p| !p.is_empty()) {
        return p.into();
    }
    repo_root().join(".venv/bin/python")
}

fn frames(n: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|k| {
            let mut s = 0x2545_F491u32.wrapping_mul(k as u32 + 7);
            (0..128 * 128 * 3)
                .map(|i| {
                    s ^= s << 13;
                    s ^= s >> 17;
                    s ^= s << 5;
                    let (y, x) = (i / 384, (i / 3) % 128);
                    ((x + 2 * y + 31 * k) as u32 % 160 + s % 96) as u8
                })
                .collect()
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Per-call seconds of `f` for about `budget` (at least 5 calls, after one warm-up).
fn time_calls(budget: Duration, mut f: impl FnMut()) -> Vec<f64> {
    f();
    let mut out = Vec::new();
    let end = Instant::now() + budget;
    while out.len() < 5 || (Instant::now() < end && out.len() < 2000) {
        let t = Instant::now();
        f();
        out.push(t.elapsed().as_secs_f64());
    }
    out
}

/// One runtime under test.
enum Runner {
    Rust(Box<OnnxFeatures>),
    Python(&'static str),
}

struct Row {
    name: &'static str,
    runner: Runner,
    times: [Vec<f64>; 2],
}

struct Py {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Py {
    fn ask(&mut self, rt: &str, b: usize, secs: f64) -> Vec<f64> {
        writeln!(self.stdin, "{rt} {b} {secs}").expect("to python");
        self.stdin.flush().expect("to python");
        let mut line = String::new();
        self.stdout.read_line(&mut line).expect("from python");
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("python answered {line:?}: {e}"))
    }
}

fn main() {
    // `cargo bench` passes --bench; nothing else to parse.
    let spec = env_or("ONNX_BENCH_SPEC", "efficientnet-lite0:block3");
    let layout = env_or("ONNX_BENCH_LAYOUT", "nhwc-uint8");
    let rounds: usize = env_or("ONNX_BENCH_ROUNDS", "8")
        .parse()
        .expect("ONNX_BENCH_ROUNDS");
    let slice: f64 = env_or("ONNX_BENCH_SLICE", "0.4")
        .parse()
        .expect("ONNX_BENCH_SLICE");
    let threads: usize = env_or(
        "ONNX_BENCH_THREADS",
        &std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .to_string(),
    )
    .parse()
    .expect("ONNX_BENCH_THREADS");
    let py = python();
    let dir = repo_root().join("target/onnx-bench");
    std::fs::create_dir_all(&dir).expect("bench dir");
    let model = dir.join(format!("{}-{layout}.onnx", spec.replace([':', '@'], "-")));
    if !model.exists() {
        eprintln!("exporting {spec} ({layout}) to {}", model.display());
        let st = Command::new(&py)
            .args(["-m", "vservo.export", &spec, "--layout", &layout, "--out"])
            .arg(&model)
            .status()
            .expect("run python -m vservo.export (set VSERVO_PYTHON)");
        assert!(st.success(), "export failed");
    }
    let imgs = frames(BATCHES[BATCHES.len() - 1]);
    let refs: Vec<&[u8]> = imgs.iter().map(|v| v.as_slice()).collect();
    let frames_file = dir.join("frames.u8");
    std::fs::write(&frames_file, imgs.concat()).expect("frames file");

    let mut rows = Vec::new();
    for (name, backend) in [("Rust tract", Backend::Tract), ("Rust ort", Backend::Ort)] {
        if !backend.compiled() {
            println!(
                "{name}: not compiled in (cargo feature vs-features/{})",
                backend.name()
            );
            continue;
        }
        let opts = OnnxOptions {
            backend: Some(backend),
            threads: Some(threads),
            ort_library: None,
        };
        let t = Instant::now();
        match OnnxFeatures::open(&model, &opts) {
            Ok(ex) => {
                println!("{name}: loaded in {:.2} s", t.elapsed().as_secs_f64());
                rows.push(Row {
                    name,
                    runner: Runner::Rust(Box::new(ex)),
                    times: [Vec::new(), Vec::new()],
                })
            }
            Err(e) => println!("{name}: skipped: {e}"),
        }
    }
    if let Some(lib) = find_onnxruntime() {
        println!("ONNX Runtime library for ort: {}", lib.display());
    }
    // The backends must agree before their times mean anything.
    {
        let mut outs = Vec::new();
        for r in rows.iter_mut() {
            if let Runner::Rust(ex) = &mut r.runner {
                outs.push(ex.extract_vec(&refs, 128, 128).expect("extract"));
            }
        }
        if let [a, b] = &outs[..] {
            let (mut diff, mut scale) = (0f32, 1f32);
            for (x, y) in a.iter().zip(b) {
                for (u, v) in x.data.iter().zip(&y.data) {
                    diff = diff.max((u - v).abs());
                    scale = scale.max(v.abs());
                }
            }
            println!(
                "tract vs ort on {} frames: max |diff| {diff:.3e} (relative {:.3e})",
                refs.len(),
                diff / scale
            );
        }
    }
    let mut child = Command::new(&py)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx_python.py"))
        .arg(&model)
        .arg(&spec)
        .arg(&frames_file)
        .args(["--threads", &threads.to_string(), "--layout", &layout])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("run benches/onnx_python.py");
    let mut pyp = Py {
        stdin: child.stdin.take().expect("stdin"),
        stdout: BufReader::new(child.stdout.take().expect("stdout")),
        child,
    };
    let mut versions = String::new();
    pyp.stdout
        .read_line(&mut versions)
        .expect("python versions");
    rows.push(Row {
        name: "ONNX Runtime (Python)",
        runner: Runner::Python("onnxruntime"),
        times: [Vec::new(), Vec::new()],
    });
    rows.push(Row {
        name: "torch eager",
        runner: Runner::Python("torch"),
        times: [Vec::new(), Vec::new()],
    });

    let n_rows = rows.len();
    for round in 0..rounds {
        for (bi, &b) in BATCHES.iter().enumerate() {
            for k in 0..n_rows {
                let r = &mut rows[(k + round) % n_rows];
                let t = match &mut r.runner {
                    Runner::Rust(ex) => {
                        let mut out = vec![FeatureMaps::zeros(1, 1, 1); b];
                        time_calls(Duration::from_secs_f64(slice), || {
                            ex.extract(&refs[..b], 128, 128, &mut out).expect("extract");
                        })
                    }
                    Runner::Python(rt) => pyp.ask(rt, b, slice),
                };
                r.times[bi].extend(t);
            }
        }
    }
    let _ = writeln!(pyp.stdin);
    let _ = pyp.child.wait();

    let mut meds: Vec<[f64; 2]> = Vec::new();
    for r in &mut rows {
        meds.push([median(&mut r.times[0]), median(&mut r.times[1])]);
    }
    let base = meds[rows
        .iter()
        .position(|r| r.name.starts_with("ONNX Runtime"))
        .expect("baseline row")];
    println!();
    println!(
        "{spec} ({layout}), {threads} threads, {rounds} interleaved rounds of {slice} s slices; \
         versions {}",
        versions.trim()
    );
    println!("| runtime | batch 1: ms/frame | x ORT-Python | batch 16: ms/frame | x ORT-Python |");
    println!("| --- | ---: | ---: | ---: | ---: |");
    for (r, m) in rows.iter().zip(&meds) {
        let cell = |bi: usize| {
            format!(
                "{:.2} | {:.2}x",
                1e3 * m[bi] / BATCHES[bi] as f64,
                m[bi] / base[bi]
            )
        };
        println!("| {} | {} | {} |", r.name, cell(0), cell(1));
    }
    for (r, m) in rows.iter().zip(&meds) {
        if r.name.starts_with("Rust") {
            let worst = (0..2).map(|bi| m[bi] / base[bi]).fold(0.0, f64::max);
            println!(
                "{}: {} the 1.5x goal (worst ratio {worst:.2}x)",
                r.name,
                if worst <= 1.5 { "meets" } else { "misses" }
            );
        }
    }
}
