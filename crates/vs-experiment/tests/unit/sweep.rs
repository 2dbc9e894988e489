//! The unit tests of `sweep` (src/sweep.rs), through its public interface.

use serde_json::json;
use std::path::Path;
use vs_experiment::config::{Method, RunConfig};
use vs_experiment::sweep::*;
use vs_protocol::Progress;

const GRID: &str = r#"
[sweep]
name = "t"
cpus_per_cell = 2
memory_gb = { default = 3, "efficientnet-lite0:block7" = 14 }

[base]
methods = ["unweighted", "fqi"]
train = { iterations = 10 }

[grid]
features = ["pixels", "efficientnet-lite0:block7"]
seed = [0, 1]
"train.batch_size" = [8]

[budgets.small]
n_test = 3
train = { seed = 9 }
"#;

#[test]
fn a_grid_file_expands_into_its_cells() {
    let g = Grid::from_toml(GRID, "file", None).unwrap();
    assert_eq!(
        (g.name.as_str(), g.kind, g.cpus_per_cell),
        ("t", GridKind::Pipeline, 2)
    );
    assert_eq!(g.memory_gb["default"], 3.0);
    assert_eq!(g.memory_gb["efficientnet-lite0:block7"], 14.0);
    assert_eq!(g.cells.len(), 4);
    let base = RunConfig::default();
    let cfgs: Vec<RunConfig> = g.cells.iter().map(|c| c.config(&base).unwrap()).collect();
    for (c, cfg) in g.cells.iter().zip(&cfgs) {
        // [base], the axes (the seed axis sets every seed), the cell's threads.
        assert_eq!(cfg.methods, vec![Method::Unweighted, Method::Fqi]);
        assert_eq!((cfg.train.iterations, cfg.train.batch_size), (10, 8));
        assert_eq!(cfg.torch_threads, Some(2));
        let seed = c
            .point
            .iter()
            .find(|(k, _)| k == "seed")
            .unwrap()
            .1
            .as_u64()
            .unwrap();
        assert_eq!(
            (
                cfg.data.seed,
                cfg.train.seed,
                cfg.fqi.noise_seed,
                cfg.cem.seed,
                cfg.cem.noise_seed
            ),
            (seed, seed, seed, seed, seed)
        );
        assert!(
            c.name.len() <= 87
                && c.name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || "=-_.".contains(ch))
        );
    }
    let names: std::collections::HashSet<_> = g.cells.iter().map(|c| &c.name).collect();
    assert_eq!(names.len(), 4);
    assert_eq!(g.cells[0].label, "features=pixels, seed=0, batch_size=8");
    // A budget's overrides merge over [base] (key by key in tables), the axes over both.
    let s = Grid::from_toml(GRID, "file", Some("small")).unwrap();
    let cfg = s.cells[0].config(&base).unwrap();
    assert_eq!(
        (cfg.n_test, cfg.train.iterations, cfg.train.seed),
        (3, 10, 0)
    );
    // The same file expands the same way every time (cell names are stable).
    assert_eq!(Grid::from_toml(GRID, "file", None).unwrap(), g);
}

#[test]
fn bad_grid_files_say_what_is_wrong() {
    let err = |text: &str, budget: Option<&str>| {
        format!("{:#}", Grid::from_toml(text, "f", budget).unwrap_err())
    };
    assert!(err("[grid]\n", None).contains("at least one axis"));
    assert!(err("[grid]\nfeatures = []\n", None).contains("non-empty list"));
    assert!(err("[grid]\nfeatures = \"pixels\"\n", None).contains("non-empty list"));
    assert!(err("[grid]\nn_f = [1]\n", Some("big")).contains("no [budgets.big] (have: none)"));
    assert!(err("[sweep]\nkind = \"rl\"\n[grid]\nn_f = [1]\n", None).contains("kind"));
    assert!(err("[sweep]\ncpus_per_cell = 0\n[grid]\nn_f = [1]\n", None).contains("cpus_per_cell"));
    assert!(err("[gird]\nn_f = [1]\n", None).contains("unknown table [gird]"));
    assert!(err("[grid]\nn_f = [1, 1]\n", None).contains("same point"));
    assert!(err("grid = 3 = 4", None).contains("parsing"));
    // A bad value or key fails when the cell's config is made, naming the key.
    let g = Grid::from_toml("[grid]\nn_f = [0]\n\"fqi.nuu\" = [1]\n", "f", None).unwrap();
    let e = format!(
        "{:#}",
        g.cells[0].config(&RunConfig::default()).unwrap_err()
    );
    assert!(e.contains("nuu"), "{e}");
    let g = Grid::from_toml("[grid]\n\"fqi.nu\" = [-1.0]\n", "f", None).unwrap();
    let e = format!(
        "{:#}",
        g.cells[0].config(&RunConfig::default()).unwrap_err()
    );
    assert!(e.contains("fqi.nu"), "{e}");
}

#[test]
fn a_classical_grid_gives_each_cell_its_variant() {
    let g = Grid::from_toml(
        "[sweep]\nkind = \"classical\"\n[base]\nn_test = 2\n[grid]\nvariant = [\"zero\", \"pbvs-pose\"]\n",
        "ibvs",
        None,
    )
    .unwrap();
    assert_eq!(g.kind, GridKind::Classical);
    assert_eq!(
        g.cells[1].overrides,
        json!({"n_test": 2, "variants": ["pbvs-pose"]})
    );
    assert_eq!(g.cells[1].label, "pbvs-pose");
    assert!(run_grid(
        &g,
        &RunConfig::default(),
        Path::new("/nonexistent"),
        Path::new("/x"),
        None,
        Progress::Hidden
    )
    .unwrap_err()
    .to_string()
    .contains("python -m vservo.sweep"));
}
