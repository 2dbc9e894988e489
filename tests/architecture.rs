//! The layout as its architecture (docs/architecture.md): no import cycle between the
//! modules of any crate, and the dependencies between crates point one way: the evaluation
//! protocol (vs-protocol) knows no other vs-* crate, the algorithms (vs-fqi) know no
//! simulator, renderer or ONNX runtime, the classical baselines know no learning algorithm,
//! clap lives only in the CLI crate, the bindings and the binaries sit on top.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The top-level module a source file belongs to (`src/a.rs` and `src/a/b.rs` are `a`); None
/// for the crate root and for binaries (`src/bin/`), which nothing imports.
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    match first.as_str() {
        "lib.rs" | "main.rs" | "bin" => None,
        f => Some(f.trim_end_matches(".rs").to_string()),
    }
}

/// The top-level modules `text` names through `crate::<module>`, comments left out.
fn crate_refs(text: &str) -> BTreeSet<String> {
    let mut refs = BTreeSet::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let before = rest[..i].chars().last();
            rest = &rest[i + "crate::".len()..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                continue; // e.g. `vs_crate::`
            }
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                refs.insert(name);
            }
        }
        // `use crate::{a::x, b}` names several modules in one brace.
        if let Some(i) = code.find("crate::{") {
            for part in code[i + "crate::{".len()..].split([',', '}']) {
                let name: String = part
                    .trim()
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if !name.is_empty() {
                    refs.insert(name);
                }
            }
        }
    }
    refs
}

/// The module graph of the crate whose sources are under `src`: module -> modules it uses.
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<String> = files.iter().filter_map(|f| module_of(src, f)).collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = modules
        .iter()
        .map(|m| (m.clone(), BTreeSet::new()))
        .collect();
    for f in &files {
        let Some(m) = module_of(src, f) else { continue };
        let text = std::fs::read_to_string(f).unwrap();
        // Unit tests may reach anywhere in their crate; they are not part of the layering.
        let text = text.split("#[cfg(test)]").next().unwrap_or("");
        for r in crate_refs(text) {
            if r != m && modules.contains(&r) {
                graph.get_mut(&m).unwrap().insert(r);
            }
        }
    }
    graph
}

/// One cycle of `graph`, if it has any (as the list of modules along it).
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in &graph[n] {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let start = stack.iter().position(|s| s == m).unwrap();
                    let mut cycle = stack[start..].to_vec();
                    cycle.push(m.clone());
                    return Some(cycle);
                }
                0 => {
                    if let Some(c) = visit(m, graph, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            let mut stack = Vec::new();
            if let Some(c) = visit(n, graph, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

fn crates() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(workspace().join("crates"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("Cargo.toml").exists())
        .collect();
    v.sort();
    v
}

#[test]
fn the_cycle_finder_finds_a_planted_cycle() {
    // The check below must be able to fail: a -> b -> c -> a is found, a DAG is not.
    let g = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
            g.entry(b.to_string()).or_default();
        }
        g
    };
    let cyclic = g(&[("a", "b"), ("b", "c"), ("c", "a"), ("d", "a")]);
    let c = find_cycle(&cyclic).expect("the planted cycle");
    assert_eq!(c.first(), c.last());
    assert_eq!(c.len(), 4);
    assert!(find_cycle(&g(&[("a", "b"), ("b", "c"), ("a", "c")])).is_none());
    assert_eq!(
        crate_refs("use crate::{cache::FileLock, config::RunConfig};\n// crate::x\nvs_crate::y"),
        ["cache", "config"].iter().map(|s| s.to_string()).collect()
    );
}

#[test]
fn no_crate_has_an_import_cycle_between_its_modules() {
    let mut checked = 0;
    for dir in crates() {
        let graph = module_graph(&dir.join("src"));
        if let Some(cycle) = find_cycle(&graph) {
            panic!(
                "import cycle in {}: {}",
                dir.file_name().unwrap().to_string_lossy(),
                cycle.join(" -> ")
            );
        }
        checked += graph.len();
    }
    assert!(
        checked > 30,
        "only {checked} modules found: is the layout where this test looks?"
    );
}

/// The `[dependencies]` of a crate's manifest (names only; dev-dependencies left out).
fn dependencies(manifest: &Path) -> BTreeSet<String> {
    let text = std::fs::read_to_string(manifest).unwrap();
    let mut deps = BTreeSet::new();
    let mut in_deps = false;
    for line in text.lines() {
        let l = line.trim();
        if l.starts_with('[') {
            in_deps = l == "[dependencies]";
            continue;
        }
        if in_deps && !l.is_empty() && !l.starts_with('#') {
            let name: String = l
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '-' || *c == '_')
                .collect();
            deps.insert(name);
        }
    }
    deps
}

#[test]
fn crate_dependencies_point_one_way() {
    let deps: BTreeMap<String, BTreeSet<String>> = crates()
        .iter()
        .map(|d| {
            (
                d.file_name().unwrap().to_string_lossy().to_string(),
                dependencies(&d.join("Cargo.toml")),
            )
        })
        .collect();
    let of = |c: &str| deps.get(c).unwrap_or_else(|| panic!("no crate {c}"));
    // The layers (docs/architecture.md), each allowed to use only those before it.
    let layers: [(&str, &[&str]); 10] = [
        ("vs-sim", &[]),
        ("vs-dynamics", &[]),
        ("vs-protocol", &[]),
        // ROS 2 bags (MCAP + CDR): a leaf knowing no vs-* crate; the experiment crate maps
        // episodes onto it (strips, `sim episode --bag`), the binaries read bags with it.
        ("vs-bag", &[]),
        ("vs-features", &["vs-dynamics"]),
        ("vs-fqi", &["vs-dynamics", "vs-protocol"]),
        ("vs-baselines", &["vs-sim", "vs-dynamics", "vs-protocol"]),
        // vs-experiment composes: the imitate method's ground-truth teacher is a classical
        // law (vs-baselines) handed to a vs-fqi algorithm that knows no simulator (issue 35).
        (
            "vs-experiment",
            &[
                "vs-sim",
                "vs-dynamics",
                "vs-features",
                "vs-protocol",
                "vs-fqi",
                "vs-baselines",
                "vs-bag",
            ],
        ),
        (
            "vs-cli",
            &[
                "vs-sim",
                "vs-dynamics",
                "vs-features",
                "vs-protocol",
                "vs-fqi",
                "vs-baselines",
                "vs-experiment",
                "vs-bag",
            ],
        ),
        (
            "vs-py",
            &[
                "vs-sim",
                "vs-dynamics",
                "vs-features",
                "vs-protocol",
                "vs-fqi",
                "vs-baselines",
                "vs-experiment",
            ],
        ),
    ];
    for (c, allowed) in layers {
        for d in of(c).iter().filter(|d| d.starts_with("vs-")) {
            assert!(
                allowed.contains(&d.as_str()),
                "{c} depends on {d}: the data flows sim -> features -> dynamics -> servo -> \
                 FQI/eval, and {c} may use only {allowed:?}"
            );
        }
    }
    // The algorithms know no simulator, renderer, physics or ONNX runtime.
    for heavy in ["wgpu", "rapier3d", "ort", "tract-onnx", "pyo3", "clap"] {
        assert!(!of("vs-fqi").contains(heavy), "vs-fqi depends on {heavy}");
    }
    // The classical baselines are judged by the protocol, not built on the learning crate:
    // they and the algorithms share vs-protocol and know nothing of each other.
    assert!(
        !of("vs-baselines").contains("vs-fqi"),
        "vs-baselines depends on vs-fqi: the protocol it needs is vs-protocol's"
    );
    assert!(
        !of("vs-fqi").contains("vs-baselines"),
        "vs-fqi depends on vs-baselines"
    );
    // The protocol is a leaf: serde, thiserror and indicatif, nothing heavier.
    for d in of("vs-protocol") {
        assert!(
            ["serde", "thiserror", "indicatif"].contains(&d.as_str()),
            "vs-protocol depends on {d}: it holds episodes, seeds and statistics only"
        );
    }
    // clap only in the CLI crate.
    for (c, d) in &deps {
        if c != "vs-cli" {
            assert!(!d.contains("clap"), "{c} depends on clap (only vs-cli may)");
        }
    }
    // Every crate is placed in a layer (a new crate must say where it sits).
    for c in deps.keys() {
        assert!(
            c == "vs-testkit" || layers.iter().any(|(l, _)| l == c),
            "crate {c} is in no layer of this test (nor docs/architecture.md)"
        );
    }
}
