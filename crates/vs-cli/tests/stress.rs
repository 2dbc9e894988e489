//! `fqi stress RUN_DIR` end to end (issue 36) on a tiny pixel run (horizon 8, 3 data
//! trajectories, 300 Adam iterations, methods zero, unweighted and fqi): every condition,
//! 2 test episodes per car set; stress.md and stress.json hold one cell per (condition, car
//! set, method), the default condition's learned servo costs are the run's own results, and
//! bad arguments are refused with status 2. Resume: a second call keeps every cell flown on
//! the same n, flies only the missing ones (cells taken out of stress.json come back equal)
//! and flies again a cell asked with another n.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;

mod common;

use common::{check_ok, TINY_STRESS};

fn fqi(args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fqi"));
    c.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    common::private_runtime_dir(&mut c, "vservo-stress-runtime");
    c.output().unwrap()
}

/// A finished tiny run: its directory.
fn tiny_run() -> PathBuf {
    let d = std::env::temp_dir().join(format!("vservo-stress-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let config = d.join("tiny.toml");
    std::fs::write(&config, TINY_STRESS).unwrap();
    let (out, cache) = (d.join("run"), d.join("cache"));
    let o = fqi(&[
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--cache",
        cache.to_str().unwrap(),
        "--quiet",
    ]);
    check_ok("the tiny run", &o);
    out
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn stress_flies_every_method_on_every_condition() {
    let run = tiny_run();
    let dir = run.to_str().unwrap();
    let o = fqi(&["stress", dir, "--n-test", "2", "--quiet"]);
    check_ok("fqi stress", &o);
    let md = std::fs::read_to_string(run.join("stress.md")).unwrap();
    let r = json(&run.join("stress.json"));
    let names: Vec<&str> = r["conditions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "default",
            "speed-0",
            "speed-2.5",
            "speed-4",
            "delay-1",
            "delay-2",
            "noise",
            "dark",
            "bright",
            "height-20",
            "traffic-8"
        ]
    );
    let methods: Vec<&str> = r["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert_eq!(methods, ["served", "paper", "zero", "ibvs-gt-box"]);
    assert_eq!(r["n_test"], 2);
    assert_eq!(r["horizon"], 8);
    let cells = r["cells"].as_array().unwrap();
    assert_eq!(cells.len(), names.len() * 2 * methods.len());
    for c in cells {
        let costs = c["cost"]["costs"].as_array().unwrap();
        assert_eq!(costs.len(), 2, "{c}");
        let kept = c["kept"].as_f64().unwrap();
        let steps = c["steps_to_loss"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&kept), "{c}");
        assert!(steps > 0.0 && steps <= 8.0, "{c}");
        if kept == 1.0 {
            assert_eq!(steps, 8.0, "{c}");
        }
        assert!(c["cost"]["mean"].as_f64().unwrap().is_finite());
    }
    for n in &names {
        assert!(
            md.contains(&format!("| {n} |")),
            "stress.md lacks {n}:\n{md}"
        );
    }
    assert!(
        md.contains("## train cars") && md.contains("## novel cars"),
        "{md}"
    );
    // The default condition is the run's own test: the served servo and the zero action cost
    // what results.json says (the same episodes through the same loop).
    let res = json(&run.join("results.json"));
    let served = r["served"].as_str().unwrap();
    let text = serde_json::to_string(&res).unwrap();
    for set in ["train", "novel"] {
        for (col, method) in [("served", served), ("zero", "zero")] {
            let cell = cells
                .iter()
                .find(|c| c["condition"] == "default" && c["cars"] == set && c["method"] == col)
                .unwrap();
            let mean = cell["cost"]["mean"].as_f64().unwrap();
            // results.json records each method's test stats; the served method's must be
            // among them with this very mean.
            assert!(
                text.contains(&format!("{mean}")),
                "{method} on {set}: mean {mean} not among results.json's numbers"
            );
        }
    }
    // Distractor cars change what the camera sees, not the ground truth: the zero action
    // and ground-truth IBVS cost what they do on the default task, the image servos do not.
    let costs = |cond: &str, set: &str, method: &str| {
        cells
            .iter()
            .find(|c| c["condition"] == cond && c["cars"] == set && c["method"] == method)
            .unwrap()["cost"]["costs"]
            .clone()
    };
    for set in ["train", "novel"] {
        for m in ["zero", "ibvs-gt-box"] {
            assert_eq!(
                costs("traffic-8", set, m),
                costs("default", set, m),
                "{m} {set}"
            );
        }
    }
    assert!(
        ["train", "novel"]
            .iter()
            .any(|set| costs("traffic-8", set, "served") != costs("default", set, "served")),
        "traffic changed no served cost"
    );
    resume_keeps_cells_and_flies_only_the_missing(&run);
    // Bad arguments: status 2 or a one-line error, before any work.
    let bad = fqi(&["stress", dir, "--n-test", "0"]);
    assert_eq!(
        bad.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let bad = fqi(&[
        "stress",
        dir,
        "--conditions",
        "fog",
        "--n-test",
        "1",
        "--quiet",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("error: invalid --conditions (conditions = fog): valid default, speed-0,"),
        "the error names the valid conditions: {err}"
    );
}

fn cells_of(r: &Value) -> Vec<Value> {
    r["cells"].as_array().unwrap().clone()
}

fn key(c: &Value) -> (String, String, String) {
    let s = |k: &str| c[k].as_str().unwrap().to_string();
    (s("condition"), s("cars"), s("method"))
}

fn resume_keeps_cells_and_flies_only_the_missing(run: &Path) {
    let dir = run.to_str().unwrap();
    let path = run.join("stress.json");
    let full = json(&path);
    let all = cells_of(&full);
    // Everything there on the same n: nothing flies, the report is unchanged.
    let o = fqi(&["stress", dir, "--n-test", "2"]);
    check_ok("fqi stress again", &o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stress: 0 cells flown, 88 kept"), "{err}");
    assert_eq!(cells_of(&json(&path)), all);
    // Take out a condition and one IBVS cell: only those fly, and come back equal (the same
    // episodes through the same loops); the rest is kept as it was, order included.
    let gone = |c: &Value| {
        c["condition"] == "speed-4"
            || (c["condition"] == "dark" && c["cars"] == "novel" && c["method"] == "ibvs-gt-box")
    };
    let mut partial = full.clone();
    partial["cells"] = Value::Array(all.iter().filter(|c| !gone(c)).cloned().collect());
    partial["conditions"] = Value::Array(
        full["conditions"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["name"] != "speed-4")
            .cloned()
            .collect(),
    );
    std::fs::write(&path, serde_json::to_string_pretty(&partial).unwrap()).unwrap();
    let o = fqi(&[
        "stress",
        dir,
        "--n-test",
        "2",
        "--conditions",
        "speed-4,dark",
    ]);
    check_ok("fqi stress, missing cells", &o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stress: 9 cells flown, 7 kept"), "{err}");
    let merged = json(&path);
    assert_eq!(
        merged["conditions"], full["conditions"],
        "conditions in the fixed order"
    );
    assert_eq!(merged["methods"], full["methods"]);
    let back = cells_of(&merged);
    assert_eq!(
        back.iter().map(key).collect::<Vec<_>>(),
        all.iter().map(key).collect::<Vec<_>>()
    );
    for (a, b) in back.iter().zip(&all) {
        assert_eq!(a, b, "cell {:?}", key(a));
    }
    // Another n: that condition's cells fly again (and say so), the others keep theirs.
    let o = fqi(&["stress", dir, "--n-test", "1", "--conditions", "noise"]);
    check_ok("fqi stress, another n", &o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("(2 episodes there, 1 asked)"), "{err}");
    let r = json(&path);
    assert_eq!(r["n_test"], 1);
    for c in cells_of(&r) {
        let n = c["cost"]["costs"].as_array().unwrap().len();
        assert_eq!(n, if c["condition"] == "noise" { 1 } else { 2 }, "{c}");
    }
    let md = std::fs::read_to_string(run.join("stress.md")).unwrap();
    assert!(
        md.contains("(n = 2)"),
        "stress.md shows each cell's n:\n{md}"
    );
}
