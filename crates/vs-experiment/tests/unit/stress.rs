//! The unit tests of `stress` (src/stress.rs), through its public interface.

use vs_experiment::stress::*;
use vs_experiment::validate::ConfigError;
use vs_fqi::rollout::Rollout;
use vs_protocol::CarSet;
use vs_sim::stress::StressParams;
use vs_sim::task::TaskParams;

#[test]
fn every_condition_is_a_valid_task_that_differs_from_the_default() {
    let base = TaskParams::default();
    let all = conditions();
    let mut names: Vec<_> = all.iter().map(|c| c.name).collect();
    names.dedup();
    assert_eq!(names.len(), all.len());
    for (i, c) in all.iter().enumerate() {
        let t = c.task_of(&base).unwrap();
        assert_eq!(t == base, i == 0, "{}", c.name);
    }
    // The height condition keeps the car at the image centre, 2h down the optical axis.
    let [x, _, z] = StressParams::desired_offset_at(15.05);
    assert_eq!([x, z], [base.desired_offset[0], base.desired_offset[2]]);
}

#[test]
fn outcomes_count_kept_episodes_and_steps_to_loss() {
    let r = |n: usize| Rollout {
        costs: vec![0.5; n],
        total_cost: 0.5 * n as f64,
        transitions: vec![],
    };
    let o = [
        Outcome::of_rollout(&r(10), 10),
        Outcome::of_rollout(&r(4), 10),
    ];
    assert!(o[0].kept && !o[1].kept);
    let c = Cell::new("x", CarSet::Train, "m", None, &o).unwrap();
    assert_eq!((c.kept, c.steps_to_loss), (0.5, 7.0));
    assert_eq!(c.cost.mean, 3.5);
}

fn cell(condition: &str, cars: CarSet, method: &str, n: usize, gain: Option<f64>) -> Cell {
    let o = vec![
        Outcome {
            cost: 1.0,
            steps: 8,
            kept: true
        };
        n
    ];
    Cell::new(condition, cars, method, gain, &o).unwrap()
}

#[test]
fn merge_orders_conditions_and_methods_and_replaces_cells() {
    let mut r = StressReport {
        run_dir: "r".into(),
        served: "fqi".into(),
        n_test: 2,
        horizon: 8,
        conditions: vec![],
        methods: vec![],
        cells: vec![],
        seconds: 0.0,
    };
    r.merge(vec![
        cell("noise", CarSet::Novel, "ibvs-csrt", 1, Some(1.5)),
        cell("noise", CarSet::Train, "zero", 2, None),
        cell("default", CarSet::Train, "served", 2, None),
        cell("default", CarSet::Train, "aaa", 2, None),
        cell("default", CarSet::Train, IBVS_GT_BOX, 2, None),
    ]);
    let names: Vec<_> = r.conditions.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["default", "noise"]);
    assert_eq!(
        r.methods,
        ["served", "zero", IBVS_GT_BOX, "ibvs-csrt", "aaa"]
    );
    assert_eq!(r.cells[0].method, "served");
    assert_eq!(r.cells.last().unwrap().method, "ibvs-csrt");
    // Same key: replaced, not doubled.
    r.merge(vec![cell(
        "noise",
        CarSet::Novel,
        "ibvs-csrt",
        3,
        Some(1.5),
    )]);
    assert_eq!(r.cells.len(), 5);
    assert_eq!(r.cell("noise", CarSet::Novel, "ibvs-csrt").unwrap().n(), 3);
    // Resume: same n and gain kept; another n or gain (a missing gain on the
    // ground-truth IBVS column is the old default's) flies again.
    assert!(r
        .reusable("noise", CarSet::Train, "zero", 2, None)
        .is_some());
    assert!(r
        .reusable("noise", CarSet::Train, "zero", 3, None)
        .is_none());
    assert!(r
        .reusable("default", CarSet::Train, IBVS_GT_BOX, 2, Some(IBVS_GAIN))
        .is_some());
    assert!(r
        .reusable("default", CarSet::Train, IBVS_GT_BOX, 2, Some(1.0))
        .is_none());
    assert!(r
        .reusable("noise", CarSet::Train, "served", 2, None)
        .is_none());
    let md = stress_markdown(&r);
    assert!(
        md.contains("(n = 3)") && md.contains("ibvs-csrt at gain 1.50"),
        "{md}"
    );
    // The schema round-trips, and a cell without `gain` (today's stress.json) reads.
    let text = serde_json::to_string(&r).unwrap();
    assert_eq!(serde_json::from_str::<StressReport>(&text).unwrap(), r);
    let old = r#"{"condition":"default","cars":"train","method":"zero","cost":{"mean":1.0,"stderr":0.0,"costs":[1.0]},"kept":1.0,"steps_to_loss":8.0}"#;
    assert_eq!(serde_json::from_str::<Cell>(old).unwrap().gain, None);
}

#[test]
fn a_bad_condition_name_names_the_valid_ones() {
    let e = select_conditions(&["fog".into()]).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("unknown stress condition \"fog\"") && msg.contains("speed-2.5"),
        "{msg}"
    );
    assert!(e.chain().any(|c| c.is::<ConfigError>()));
    let two = select_conditions(&["noise".into(), "default".into()]).unwrap();
    assert_eq!(
        two.iter().map(|c| c.name).collect::<Vec<_>>(),
        ["default", "noise"]
    );
}
