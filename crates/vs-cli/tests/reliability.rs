//! Issue 11 end to end, through the `fqi` binary on a tiny config (3 data trajectories of 8
//! steps, 300 Adam iterations, 2 FQI sampling iterations, 3 CEM iterations, 2 test episodes
//! per car set; a few seconds per run):
//!
//! * a run killed with SIGKILL during dynamics training, and one killed during CEM, resumed
//!   with `fqi --resume`, end with results bitwise those of an uninterrupted run;
//! * RAYON_NUM_THREADS=1 and 2 give bitwise the same data set, features, model, theta files
//!   and results;
//! * two runs sharing one fresh cache at the same time both finish, each artifact is built
//!   once, and the cache is valid afterwards;
//! * corrupt or truncated cache files are reported in one line, moved aside and rebuilt;
//! * bad flags and config values exit with status 2 and one line naming the value and its
//!   valid range, before any work (no run directory, no cache).
//!
//! Wall-clock fields (`seconds`, and `stages`, the wall time per stage of the process that
//! finished the run) are the only ones left out of the comparisons.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;

use common::{check_ok, TINY};

/// A fresh directory for one test case.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vservo-reliability-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn config() -> PathBuf {
    static C: OnceLock<PathBuf> = OnceLock::new();
    C.get_or_init(|| {
        let d = scratch("config");
        let p = d.join("tiny.toml");
        std::fs::write(&p, TINY).unwrap();
        p
    })
    .clone()
}

fn fqi(args: &[&str], threads: usize) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fqi"));
    c.args(args)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    common::private_runtime_dir(&mut c, "vservo-reliability-runtime");
    c
}

/// A refused invocation (`what`): exit status 2 and one line on stderr naming every `wants`.
fn assert_refused(what: &str, r: &std::process::Output, wants: &[&str]) {
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(2), "{what}: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{what}: not one line:\n{err}");
    for w in wants {
        assert!(
            lines[0].contains(w),
            "{what}: {w:?} missing in {:?}",
            lines[0]
        );
    }
}

/// `fqi` on the tiny config with `--out out --cache cache` ([`run_args`]).
fn fqi_run(out: &Path, cache: &Path, threads: usize) -> Command {
    let args = run_args(out, cache);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    fqi(&args, threads)
}

fn run_args<'a>(out: &'a Path, cache: &'a Path) -> Vec<String> {
    vec![
        "--config".into(),
        config().display().to_string(),
        "--out".into(),
        out.display().to_string(),
        "--cache".into(),
        cache.display().to_string(),
        "--quiet".into(),
    ]
}

/// A whole tiny run: (run directory, cache).
fn tiny_run(name: &str, threads: usize) -> (PathBuf, PathBuf) {
    let d = scratch(name);
    let (out, cache) = (d.join("run"), d.join("cache"));
    let o = fqi_run(&out, &cache, threads).output().unwrap();
    check_ok(name, &o);
    (out, cache)
}

/// The uninterrupted run on 2 threads that the others are compared with.
fn baseline() -> &'static (PathBuf, PathBuf) {
    static B: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    B.get_or_init(|| tiny_run("baseline", 2))
}

/// The stage names of a run's results.json, after checking that their times are finite and
/// add up to no more than the run's.
fn stages(dir: &Path) -> Vec<String> {
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    let stages = v["stages"].as_array().expect("results.json has stages");
    let total: f64 = stages.iter().map(|s| s["seconds"].as_f64().unwrap()).sum();
    assert!(
        total.is_finite() && total <= v["seconds"].as_f64().unwrap(),
        "stages {total} s in a run of {} s",
        v["seconds"]
    );
    stages
        .iter()
        .map(|s| s["name"].as_str().unwrap().to_string())
        .collect()
}

/// `v` without its wall-clock fields.
fn strip_seconds(v: &mut Value) {
    match v {
        Value::Object(m) => {
            m.remove("seconds");
            m.remove("stages");
            m.values_mut().for_each(strip_seconds);
        }
        Value::Array(a) => a.iter_mut().for_each(strip_seconds),
        _ => {}
    }
}

fn results(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("results.json")).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    strip_seconds(&mut v);
    v
}

/// A safetensors file as (header, data section): the header as JSON (its `__metadata__` map
/// compares as a map: safetensors writes it in hash order, which differs between processes),
/// the tensor bytes exactly.
fn safetensors(p: &Path) -> (Value, Vec<u8>) {
    let b = std::fs::read(p).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    (header, b[8 + n..].to_vec())
}

/// The safetensors files of `dir` whose names start with `prefix`, as (name, header, data).
fn cached(dir: &Path, prefix: &str) -> Vec<(String, Value, Vec<u8>)> {
    files(dir, prefix)
        .into_iter()
        .filter(|f| f.0.ends_with(".safetensors"))
        .map(|(n, _)| {
            let (h, d) = safetensors(&dir.join(&n));
            (n, h, d)
        })
        .collect()
}

fn files(dir: &Path, prefix: &str) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(prefix) && !n.contains(".corrupt-")
        })
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// Two run directories hold bitwise the same outcome.
fn assert_same_run(a: &Path, b: &Path, what: &str) {
    assert_eq!(results(a), results(b), "{what}: results.json differs");
    for name in ["results.md", "config.toml"] {
        assert_eq!(
            std::fs::read(a.join(name)).unwrap(),
            std::fs::read(b.join(name)).unwrap(),
            "{what}: {name} differs"
        );
    }
    let (ta, tb) = (files(a, "theta-"), files(b, "theta-"));
    assert_eq!(ta.len(), 3, "{what}: theta files {ta:?}");
    assert!(ta == tb, "{what}: theta files differ");
    assert!(
        !b.join("checkpoints").exists(),
        "{what}: checkpoints left behind"
    );
}

/// Start a run and SIGKILL it as soon as `checkpoint` exists in its run directory; returns
/// (run directory, cache).
fn killed_run(name: &str, checkpoint: &str) -> (PathBuf, PathBuf) {
    let d = scratch(name);
    let (out, cache) = (d.join("run"), d.join("cache"));
    let mut child: Child = fqi_run(&out, &cache, 2).spawn().unwrap();
    let target = out.join("checkpoints").join(checkpoint);
    let t = Instant::now();
    while !target.exists() {
        if let Some(status) = child.try_wait().unwrap() {
            let o = child.wait_with_output().unwrap();
            panic!(
                "{name}: the run ended ({status}) before {} appeared:\n{}",
                target.display(),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "{name}: no checkpoint"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(
        !status.success(),
        "{name}: the run finished before the kill"
    );
    (out, cache)
}

fn resume(out: &Path, threads: usize) -> Output {
    let o = fqi(
        &["--resume", &out.display().to_string(), "--quiet"],
        threads,
    )
    .output()
    .unwrap();
    check_ok("resume", &o);
    o
}

#[test]
fn fqi_diagnose_prints_one_row_per_validation_and_plots_the_choice() {
    let (out, _) = baseline();
    let o = fqi(&["diagnose", &out.display().to_string()], 2)
        .output()
        .unwrap();
    check_ok("diagnose", &o);
    let table = String::from_utf8_lossy(&o.stdout);
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| ") && l.chars().nth(2).is_some_and(|c| c.is_ascii_digit()))
        .collect();
    // S = 2 sampling iterations and the final validation; exactly one chosen theta
    assert_eq!(rows.len(), 3, "{table}");
    assert_eq!(table.matches("(chosen)").count(), 1, "{table}");
    // the sampling iterations carry diagnostics, the final row none
    assert!(!rows[0].contains('—') && !rows[1].contains('—'), "{table}");
    assert!(rows[2].contains('—'), "{table}");
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let method = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["method"] == "fqi")
        .expect("the tiny run has FQI");
    assert_eq!(method["selection_trajectories"], 30, "3 validations of 10");
    let hist = method["fqi_history"].as_array().unwrap();
    let d = &hist[0]["diagnostics"];
    assert_eq!(
        d["n_samples"].as_u64(),
        hist[0]["n_samples"].as_u64(),
        "{d}"
    );
    let img = image::open(out.join("fqi-diagnostics.png"))
        .unwrap()
        .to_rgb8();
    assert!(img.pixels().any(|p| p.0 != [255, 255, 255]));
    // A directory without a run: one line, failure.
    let o = fqi(&["diagnose", "/nonexistent-run-dir"], 2)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("results.json"), "{err}");
}

#[test]
fn a_run_killed_in_training_resumes_to_bitwise_the_uninterrupted_results() {
    let (out, cache) = killed_run("kill-train", "train.safetensors");
    // Killed mid-training: a training checkpoint, no model in the cache yet.
    assert!(
        files(&cache, "model-").is_empty(),
        "the model was finished before the kill"
    );
    assert!(files(&cache, "data-").len() == 2, "data set and its digest");
    let o = resume(&out, 2);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("resuming locally_connected at iteration"),
        "{err}"
    );
    let (base_out, base_cache) = baseline();
    assert_same_run(base_out, &out, "resumed after a kill in training");
    assert!(cached(base_cache, "model-") == cached(&cache, "model-"));
    let _ = std::fs::remove_dir_all(out.parent().unwrap());
}

#[test]
fn a_run_killed_in_cem_resumes_to_bitwise_the_uninterrupted_results() {
    let (out, _cache) = killed_run("kill-cem", "learn-cem-unweighted.json");
    let ck = out.join("checkpoints");
    // Killed inside CEM: the methods before it are done, CEM itself is not.
    assert!(ck.join("method-unweighted.json").exists());
    assert!(!ck.join("method-cem-unweighted.json").exists());
    let o = resume(&out, 2);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("evaluated before the interruption"), "{err}");
    assert!(
        err.contains("unweighted features + CEM: resuming after iteration"),
        "{err}"
    );
    assert!(!err.contains("dynamics model: training"), "{err}");
    assert_same_run(&baseline().0, &out, "resumed after a kill in CEM");
    // A finished run has nothing to resume: exit 2, one line.
    let o = fqi(&["--resume", &out.display().to_string()], 2)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(out.parent().unwrap());
}

#[test]
fn one_and_two_threads_give_bitwise_the_same_data_model_theta_and_results() {
    let (out1, cache1) = tiny_run("threads-1", 1);
    let (out2, cache2) = baseline();
    assert_same_run(out2, &out1, "RAYON_NUM_THREADS=1 vs 2");
    for prefix in ["data-", "features-", "model-"] {
        let (a, b) = (cached(cache2, prefix), cached(&cache1, prefix));
        assert_eq!(a.len(), 1, "{prefix}");
        assert!(a == b, "{prefix} files differ between 1 and 2 threads");
    }
    let _ = std::fs::remove_dir_all(out1.parent().unwrap());
}

#[test]
fn two_runs_sharing_a_fresh_cache_both_finish_and_build_each_artifact_once() {
    let d = scratch("shared-cache");
    let cache = d.join("cache");
    let outs = [d.join("run-a"), d.join("run-b")];
    let children: Vec<Child> = outs
        .iter()
        .map(|out| fqi_run(out, &cache, 1).spawn().unwrap())
        .collect();
    let outputs: Vec<Output> = children
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    for o in &outputs {
        check_ok("a run sharing the cache", o);
    }
    let stderr: String = outputs
        .iter()
        .map(|o| String::from_utf8_lossy(&o.stderr).into_owned())
        .collect();
    for built in [
        "dynamics data: 3 trajectories",
        "features: pixels of",
        "dynamics model: training",
    ] {
        assert_eq!(stderr.matches(built).count(), 1, "{built:?}:\n{stderr}");
    }
    // One file (and its digest) per artifact, no temporaries, and each is sound: a third run
    // reuses all of it and gets the first runs' results.
    for prefix in ["data-", "features-", "model-"] {
        assert_eq!(files(&cache, prefix).len(), 2, "{prefix}");
    }
    let names: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        names.iter().all(|n| !n.contains("tmp")),
        "temporaries: {names:?}"
    );
    let third = d.join("run-c");
    let o = fqi_run(&third, &cache, 2).output().unwrap();
    check_ok("a third run", &o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("dynamics model: reusing"), "{err}");
    assert!(!err.contains("corrupt"), "{err}");
    // Each run records where its time went: a run that built the model its data, features and
    // training, one that reused it the loading; then the simulator and each method (the main
    // job's FQI starts from theta = 1: no per-term fit).
    let built = stages(&baseline().0);
    assert_eq!(
        built[..4],
        [
            "dynamics data",
            "features",
            "dynamics training",
            "simulator"
        ],
        "{built:?}"
    );
    let reused = stages(&third);
    assert_eq!(
        reused[..2],
        ["dynamics model (cached)", "simulator"],
        "{reused:?}"
    );
    assert_eq!(built[4..], reused[2..], "the methods' stages");
    // The run that waited reused the model (no training report); all else is equal.
    let strip = |mut v: Value| {
        v.as_object_mut().unwrap().remove("train_report");
        v
    };
    let base = strip(results(&baseline().0));
    for out in outs.iter().chain([&third]) {
        assert_eq!(strip(results(out)), base, "{}", out.display());
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn corrupt_cache_files_are_reported_moved_aside_and_rebuilt() {
    let d = scratch("corrupt");
    let cache = d.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    let (base_out, base_cache) = baseline();
    for e in std::fs::read_dir(base_cache).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, cache.join(p.file_name().unwrap())).unwrap();
        }
    }
    let only = |prefix: &str| -> PathBuf {
        let n = files(&cache, prefix)
            .into_iter()
            .map(|f| f.0)
            .find(|n| n.ends_with(".safetensors"))
            .unwrap();
        cache.join(n)
    };
    let (data, features, model) = (only("data-"), only("features-"), only("model-"));
    // Truncated data set and model; one flipped bit in the features (no format check can see
    // that one: the digest does).
    for p in [&data, &model] {
        let b = std::fs::read(p).unwrap();
        std::fs::write(p, &b[..b.len() / 2]).unwrap();
    }
    let mut b = std::fs::read(&features).unwrap();
    let i = b.len() - 100;
    b[i] ^= 0x10;
    std::fs::write(&features, &b).unwrap();
    let out = d.join("run");
    let o = fqi_run(&out, &cache, 2).output().unwrap();
    check_ok("a run on a corrupt cache", &o);
    let err = String::from_utf8_lossy(&o.stderr);
    let reports: Vec<&str> = err.lines().filter(|l| l.contains("is corrupt")).collect();
    assert_eq!(reports.len(), 3, "{err}");
    for p in [&data, &features, &model] {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            reports
                .iter()
                .any(|l| l.contains(&name) && l.contains("moved it to")),
            "{name}: {reports:?}"
        );
        let aside = std::fs::read_dir(&cache)
            .unwrap()
            .filter(|e| {
                let n = e
                    .as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .into_owned();
                n.starts_with(&name) && n.contains(".corrupt-")
            })
            .count();
        assert_eq!(aside, 1, "{name} was not moved aside");
        // Rebuilt bitwise as the original.
        assert!(
            safetensors(p) == safetensors(&base_cache.join(&name)),
            "{name} differs from the original"
        );
    }
    assert_same_run(base_out, &out, "a run that repaired its cache");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_invocations_exit_2_with_one_line_before_any_work() {
    let d = scratch("cli");
    let cfg = |name: &str, text: &str| -> String {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let zero_test = cfg("n-test-0.toml", "n_test = 0\n");
    let typo = cfg("typo.toml", "n_tset = 5\n[fqi]\ngama = 0.5\n");
    let broken = cfg("broken.toml", "n_test = \"ten\"\n");
    let bad_gamma = cfg("gamma.toml", "[fqi]\ngamma = 1.5\n");
    let long_steps = cfg("steps.toml", "[task]\nhorizon = 50\n[data]\nsteps = 60\n");
    let out = d.join("out");
    let cache = d.join("cache");
    let (o, c) = (out.display().to_string(), cache.display().to_string());
    let run = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend(["--out".into(), o.clone(), "--cache".into(), c.clone()]);
        v
    };
    // A bad value of one flag: the line names the flag and `range`.
    let flag = |name: &'static str, value: &str, range: &'static str| {
        (run(&[name, value]), vec![name, range])
    };
    let words = |w: &[&str]| -> Vec<String> { w.iter().map(|s| s.to_string()).collect() };
    // (arguments, what the one line must mention)
    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        flag("--n-test", "0", "1..=100"),
        flag("--n-test", "101", "1..=100"),
        flag("--n-test", "ten", "1..=100"),
        flag("--parallel", "0", "1..=1024"),
        flag("--sampling-iters", "0", "1..=100"),
        flag("--fqi-iters", "0", "1..="),
        flag("--cem-iters", "801", "1..=800"),
        flag("--data-trajectories", "0", "1..="),
        flag("--train-iters", "0", "1..="),
        flag("--car-speed", "-1", "0..=30"),
        flag("--torch-threads", "0", "1..="),
        flag("--seed", "-1", "0..="),
        flag("--methods", "sgd", "fqi"),
        flag("--methods", "fqi,zero,fqi", "at most once"),
        flag("--dynamics", "conv", "locally_connected"),
        flag("--features", "resnet:layer1", "pixels"),
        (run(&["--config", &zero_test]), vec!["n_test", "1..=100"]),
        (run(&["--config", &bad_gamma]), vec!["fqi.gamma", "[0, 1)"]),
        (
            run(&["--config", &long_steps]),
            vec!["data.steps", "1..=50"],
        ),
        (run(&["--config", &typo]), vec!["n_tset", "fqi.gama"]),
        (
            run(&["--config", &broken]),
            vec!["line 1", "n_test", "expected usize"],
        ),
        (
            run(&["--config", "/nonexistent/vservo.toml"]),
            vec!["--config"],
        ),
        (run(&["--bogus-flag"]), vec!["--bogus-flag"]),
        (
            words(&["--resume", &d.join("nothing").display().to_string()]),
            vec!["--resume", "checkpoints"],
        ),
        (
            words(&["--resume", &o, "--n-test", "5"]),
            vec!["--resume", "--n-test"],
        ),
        (
            words(&["sweep", "--layers", "pixels", "--n-test", "0"]),
            vec!["--n-test", "1..=100"],
        ),
        (
            words(&["data", "--out", &o, "--steps", "101"]),
            vec!["--steps", "1..=100"],
        ),
        (
            words(&["data", "--out", &o, "--trajectories", "0"]),
            vec!["--trajectories", "1..="],
        ),
        (
            words(&["train", "--data", &o, "--out", &o, "--n-f", "4"]),
            vec!["--n-f", "odd"],
        ),
    ];
    for (args, wants) in &cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        assert_refused(&format!("{args:?}"), &fqi(&a, 1).output().unwrap(), wants);
        assert!(!out.exists(), "{args:?} created {}", out.display());
        assert!(!cache.exists(), "{args:?} created {}", cache.display());
    }
    // The baselines binary the same way.
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (vec!["--n-test", "0"], vec!["--n-test", "1..=100"]),
        (vec!["--parallel", "0"], vec!["--parallel", "1..=1024"]),
        (vec!["--gains", "1:0:0.1"], vec!["--gains", "lo <= hi"]),
        (vec!["--gains", "0.5,x"], vec!["--gains", "number"]),
        (vec!["--car-speed", "-2"], vec!["--car-speed", "0..=30"]),
        (
            vec!["--variants", "ibvs-sift"],
            vec!["--variants", "pbvs-pose"],
        ),
    ];
    for (extra, wants) in &cases {
        let r = Command::new(env!("CARGO_BIN_EXE_baselines"))
            .args(["classical", "--out", &o, "--quiet"])
            .args(extra)
            .output()
            .unwrap();
        assert_refused(&format!("baselines {extra:?}"), &r, wants);
        assert!(
            !out.exists(),
            "baselines {extra:?} created {}",
            out.display()
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// One base config for every entry point: the same config file through `fqi --config` and
/// through `vservo.run_pipeline(FILE)` gives the same run (config.toml, thetas, every cost of
/// results.json), and so does the file's dict.
#[test]
#[ignore = "needs VSERVO_PYTHON"]
fn the_same_config_gives_the_same_run_from_the_cli_and_from_python() {
    let (cli, cache) = baseline();
    let d = scratch("python-entry");
    let (from_file, from_dict) = (d.join("file"), d.join("dict"));
    let script = format!(
        "import tomllib, vservo\n\
         cfg = {config:?}\n\
         vservo.run_pipeline(cfg, out={a:?}, cache={cache:?}, progress=False)\n\
         vservo.run_pipeline(tomllib.load(open(cfg, 'rb')), out={b:?}, cache={cache:?}, progress=False)\n",
        config = config().display().to_string(),
        a = from_file.display().to_string(),
        b = from_dict.display().to_string(),
        cache = cache.display().to_string(),
    );
    let o = Command::new(vs_testkit::python())
        .args(["-c", &script])
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    check_ok("vservo.run_pipeline", &o);
    let read = |dir: &Path, name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
    for py in [&from_file, &from_dict] {
        // (`--quiet` also quiets the model's training log: the one key that may differ.)
        let config = |dir: &Path| read(dir, "config.toml").replace("quiet = true", "quiet = false");
        assert_eq!(config(py), config(cli), "{}", py.display());
        assert_eq!(
            results(py)["results"],
            results(cli)["results"],
            "{}",
            py.display()
        );
        for m in ["unweighted", "cem-unweighted", "fqi"] {
            let f = format!("theta-{m}.json");
            assert_eq!(read(py, &f), read(cli, &f), "{f} of {}", py.display());
        }
    }
    // The run is the main job's servo (the base config's): the file sets none.
    let cfg = read(cli, "config.toml");
    assert!(
        cfg.contains("[servo]")
            && cfg.contains("window = 0.0625")
            && cfg.contains("feedforward = 0.2"),
        "{cfg}"
    );
}
