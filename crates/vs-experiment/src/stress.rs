//! The stress suite (issue 36, `fqi stress RUN_DIR`): a run's servo flown outside the
//! paper's condition.
//!
//! Each [`Condition`] is the run's task with one knob changed (car speed, action delay,
//! image noise, exposure, desired camera height; [`conditions`] is the fixed list). On each
//! condition and car set, on the first `n_test` test episodes, fly
//!
//! * `served`: the servo the run's `servo.json` serves, on the run's model;
//! * `paper`: the paper's servo on the same model (theta = 1, [`ServoSpec::paper`]);
//! * `zero`: the zero action;
//! * and any [`StressMethod`] the caller adds (vs-cli adds ground-truth-box IBVS: the
//!   classical baselines are vs-baselines', which this crate may not depend on, so the
//!   binary that sits on both composes them).
//!
//! The learned servos and the zero action run through [`SimSource`] (the project's one
//! episode loop, as the pipeline's evaluation does); each cell keeps the mean cost ± s.e.
//! ([`EvalStats`]), the share of episodes that keep the car in view to the horizon, and the
//! mean number of steps until the car is lost (the horizon when never). An episode "keeps the
//! car" when it runs to the horizon T; one that fails exactly on step T counts as kept (the
//! rollout's costs cannot tell the two apart, its terminal factor being 1 there).
//!
//! Writes `RUN_DIR/stress.md` and `RUN_DIR/stress.json` ([`StressReport`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use vs_dynamics::bundle::BundleServo;
use vs_dynamics::servo::{BoxMode, Theta};
use vs_dynamics::ServoSpec;
use vs_fqi::rollout::{PolicySpec, Rollout, RolloutSource};
use vs_protocol::{CarSet, Episode, EvalStats, Progress, Seeds};
use vs_sim::stress::StressParams;
use vs_sim::task::TaskParams;

use crate::artifacts::open_extractor;
use crate::config::RunConfig;
use crate::sim_source::SimSource;
use crate::validate::validate_task;

/// The report's file names in the run directory.
pub const STRESS_MD: &str = "stress.md";
pub const STRESS_JSON: &str = "stress.json";

/// One stress condition: the run's task with `edit` applied.
#[derive(Clone, Copy)]
pub struct Condition {
    /// Short name (the report's row).
    pub name: &'static str,
    /// What changes, in words.
    pub what: &'static str,
    pub edit: fn(&mut TaskParams),
}

/// The stress suite, in report order: the run's own task first.
pub fn conditions() -> Vec<Condition> {
    fn stress(t: &mut TaskParams, f: impl FnOnce(&mut StressParams)) {
        f(&mut t.stress)
    }
    vec![
        Condition {
            name: "default",
            what: "the run's task (the paper's: car 1 m/s, no delay, clean frames, 15 m)",
            edit: |_| {},
        },
        Condition {
            name: "speed-0",
            what: "a parked car (task.car_speed = 0)",
            edit: |t| t.car_speed = 0.0,
        },
        Condition {
            name: "speed-2.5",
            what: "car at 2.5 m/s, as in the authors' code (task.car_speed = 2.5)",
            edit: |t| t.car_speed = 2.5,
        },
        Condition {
            name: "speed-4",
            what: "car at 4 m/s (task.car_speed = 4)",
            edit: |t| t.car_speed = 4.0,
        },
        Condition {
            name: "delay-1",
            what: "actions applied 1 step late (task.stress.action_delay = 1)",
            edit: |t| stress(t, |s| s.action_delay = 1),
        },
        Condition {
            name: "delay-2",
            what: "actions applied 2 steps late (task.stress.action_delay = 2)",
            edit: |t| stress(t, |s| s.action_delay = 2),
        },
        Condition {
            name: "noise",
            what: "Gaussian image noise, std 8 levels (task.stress.image_noise = 8)",
            edit: |t| stress(t, |s| s.image_noise = 8.0),
        },
        Condition {
            name: "dark",
            what: "a darker scene (task.stress.exposure = 0.5)",
            edit: |t| stress(t, |s| s.exposure = 0.5),
        },
        Condition {
            name: "bright",
            what: "a brighter scene (task.stress.exposure = 1.6)",
            edit: |t| stress(t, |s| s.exposure = 1.6),
        },
        Condition {
            name: "height-20",
            what: "desired camera height 20 m instead of 15 (task.desired_offset = (-20 sqrt 3, 0, 20))",
            edit: |t| t.desired_offset = StressParams::desired_offset_at(20.0),
        },
    ]
}

/// How one episode went.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// Trajectory cost.
    pub cost: f64,
    /// Steps taken.
    pub steps: usize,
    /// The episode ran to the horizon (the car was never lost nor too close).
    pub kept: bool,
}

impl Outcome {
    /// The outcome of a rollout of a task with horizon `horizon`.
    pub fn of_rollout(r: &Rollout, horizon: usize) -> Self {
        Self {
            cost: r.total_cost,
            steps: r.costs.len(),
            kept: r.costs.len() >= horizon,
        }
    }
}

/// A method flown on every condition besides the run's servos (vs-cli: ground-truth IBVS).
pub trait StressMethod {
    /// The report's column name.
    fn name(&self) -> String;
    /// Run the method once from each episode under `task`; outcomes in episode order.
    fn run(&mut self, task: &TaskParams, episodes: &[Episode]) -> Result<Vec<Outcome>>;
}

/// One (condition, car set, method) cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub condition: String,
    pub cars: CarSet,
    pub method: String,
    /// Mean trajectory cost ± standard error (with every episode's cost).
    pub cost: EvalStats,
    /// Share of episodes that keep the car in view to the horizon.
    pub kept: f64,
    /// Mean steps until the car is lost (the horizon for an episode that keeps it).
    pub steps_to_loss: f64,
}

impl Cell {
    fn new(condition: &str, cars: CarSet, method: &str, outcomes: &[Outcome]) -> Result<Self> {
        let n = outcomes.len() as f64;
        Ok(Self {
            condition: condition.into(),
            cars,
            method: method.into(),
            cost: EvalStats::from_costs(outcomes.iter().map(|o| o.cost).collect())?,
            kept: outcomes.iter().filter(|o| o.kept).count() as f64 / n,
            steps_to_loss: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / n,
        })
    }
}

/// A condition as the report lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConditionInfo {
    pub name: String,
    pub what: String,
}

/// What `stress.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StressReport {
    pub run_dir: PathBuf,
    /// The method the run's bundle serves (the `served` column).
    pub served: String,
    pub n_test: usize,
    pub horizon: usize,
    pub conditions: Vec<ConditionInfo>,
    /// Column order.
    pub methods: Vec<String>,
    pub cells: Vec<Cell>,
    pub seconds: f64,
}

/// Options of a stress run.
#[derive(Clone, Debug)]
pub struct StressOptions {
    /// Test episodes per car set (1..=100).
    pub n_test: usize,
    /// Only these conditions (by name); empty: all of [`conditions`].
    pub only: Vec<String>,
    pub progress: Progress,
}

/// Fly the run in `run_dir` on every condition and write `stress.md` / `stress.json` there.
pub fn run_stress(
    run_dir: &Path,
    opts: &StressOptions,
    extra: &mut [&mut dyn StressMethod],
) -> Result<StressReport> {
    let start = Instant::now();
    if !(1..=Seeds::N_TEST).contains(&opts.n_test) {
        bail!(
            "invalid --n-test {}: valid 1..={} (the protocol's test episodes per car set)",
            opts.n_test,
            Seeds::N_TEST
        );
    }
    let all = conditions();
    for name in &opts.only {
        if !all.iter().any(|c| c.name == name) {
            bail!(
                "unknown stress condition {name:?}: valid {}",
                all.iter().map(|c| c.name).collect::<Vec<_>>().join(", ")
            );
        }
    }
    let chosen: Vec<Condition> = all
        .into_iter()
        .filter(|c| opts.only.is_empty() || opts.only.iter().any(|n| n == c.name))
        .collect();
    let cfg_path = run_dir.join("config.toml");
    let cfg = RunConfig::from_file(&cfg_path)
        .with_context(|| format!("reading the run's config {}", cfg_path.display()))?;
    let served = BundleServo::open(run_dir, None)
        .with_context(|| format!("opening the servo of {}", run_dir.display()))?;
    let n_cl = served.model.dynamics.n_cl();
    let served_name = served.bundle.serve.clone();
    let paper = ServoSpec::paper();
    let learned = [
        (
            "served",
            served.servo,
            PolicySpec::Servo {
                theta: served.theta.clone(),
                mode: served.servo.mode,
            },
        ),
        (
            "paper",
            paper,
            PolicySpec::Servo {
                theta: Theta::ones(n_cl),
                mode: BoxMode::Clip,
            },
        ),
    ];
    let mut methods: Vec<String> = ["served", "paper", "zero"].map(String::from).to_vec();
    methods.extend(extra.iter().map(|m| m.name()));
    let mut extractor = Some(open_extractor(&cfg)?);
    let mut cells = Vec::new();
    for c in &chosen {
        let mut task = cfg.task.clone();
        (c.edit)(&mut task);
        validate_task(&task).with_context(|| format!("stress condition {}", c.name))?;
        let mut src = SimSource::new(
            task.clone(),
            cfg.parallel,
            &served.model,
            extractor.take().expect("the extractor is handed back"),
        )?;
        src.set_progress(opts.progress);
        for cars in CarSet::ALL {
            let episodes: Vec<Episode> = Seeds::test(cars).into_iter().take(opts.n_test).collect();
            let run = |src: &mut SimSource, policy: &PolicySpec| -> Result<Vec<Outcome>> {
                let rollouts = src.rollouts(policy, 0.0, 0, &episodes, false)?;
                Ok(rollouts
                    .iter()
                    .map(|r| Outcome::of_rollout(r, task.horizon))
                    .collect())
            };
            for (name, spec, policy) in &learned {
                src.set_servo(*spec)?;
                cells.push(Cell::new(c.name, cars, name, &run(&mut src, policy)?)?);
            }
            cells.push(Cell::new(
                c.name,
                cars,
                "zero",
                &run(&mut src, &PolicySpec::Zero)?,
            )?);
            for m in extra.iter_mut() {
                let out = m.run(&task, &episodes)?;
                if out.len() != episodes.len() {
                    bail!(
                        "{} ran {} of {} episodes",
                        m.name(),
                        out.len(),
                        episodes.len()
                    );
                }
                cells.push(Cell::new(c.name, cars, &m.name(), &out)?);
            }
            if opts.progress == Progress::Bar {
                eprintln!("{:>10} {:>5} cars: done", c.name, cars.name());
            }
        }
        extractor = Some(src.into_extractor());
    }
    let report = StressReport {
        run_dir: run_dir.to_path_buf(),
        served: served_name,
        n_test: opts.n_test,
        horizon: cfg.task.horizon,
        conditions: chosen
            .iter()
            .map(|c| ConditionInfo {
                name: c.name.into(),
                what: c.what.into(),
            })
            .collect(),
        methods,
        cells,
        seconds: start.elapsed().as_secs_f64(),
    };
    write_report(run_dir, &report)?;
    Ok(report)
}

fn fmt_cost(s: &EvalStats) -> String {
    if s.mean.abs() < 0.1 {
        format!("{:.4} ± {:.4}", s.mean, s.stderr)
    } else {
        format!("{:.2} ± {:.2}", s.mean, s.stderr)
    }
}

/// The report as markdown: per car set, one row per condition and, per method, mean cost ±
/// s.e., the share that keeps the car and the mean steps until it is lost.
pub fn stress_markdown(r: &StressReport) -> String {
    let mut s = format!(
        "# Stress conditions\n\nRun {}: `served` is its servo ({}), `paper` the paper's servo \
         (theta = 1, clip) on the same model, `zero` the zero action{}. {} test episodes per \
         car set, horizon {}. Each cell: mean cost ± s.e. / share of episodes that keep the \
         car in view to the horizon / mean steps until the car is lost (the horizon when \
         never).\n\n",
        r.run_dir.display(),
        r.served,
        if r.methods.len() > 3 {
            format!(", then {}", r.methods[3..].join(", "))
        } else {
            String::new()
        },
        r.n_test,
        r.horizon
    );
    for cars in CarSet::ALL {
        s += &format!("## {} cars\n\n| condition |", cars.name());
        for m in &r.methods {
            s += &format!(" {m} |");
        }
        s += "\n| --- |";
        s += &" --- |".repeat(r.methods.len());
        s += "\n";
        for c in &r.conditions {
            s += &format!("| {} |", c.name);
            for m in &r.methods {
                match r
                    .cells
                    .iter()
                    .find(|x| x.condition == c.name && x.cars == cars && &x.method == m)
                {
                    Some(x) => {
                        s += &format!(
                            " {} / {:.0}% / {:.1} |",
                            fmt_cost(&x.cost),
                            100.0 * x.kept,
                            x.steps_to_loss
                        )
                    }
                    None => s += " — |",
                }
            }
            s += "\n";
        }
        s += "\n";
    }
    s += "## Conditions\n\n";
    for c in &r.conditions {
        s += &format!("* `{}`: {}\n", c.name, c.what);
    }
    s
}

/// Write `stress.md` and `stress.json` into `dir`.
pub fn write_report(dir: &Path, r: &StressReport) -> Result<()> {
    let md = dir.join(STRESS_MD);
    std::fs::write(&md, stress_markdown(r)).with_context(|| format!("writing {}", md.display()))?;
    let json = dir.join(STRESS_JSON);
    std::fs::write(&json, serde_json::to_string_pretty(r)?)
        .with_context(|| format!("writing {}", json.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_condition_is_a_valid_task_that_differs_from_the_default() {
        let base = TaskParams::default();
        let all = conditions();
        let mut names: Vec<_> = all.iter().map(|c| c.name).collect();
        names.dedup();
        assert_eq!(names.len(), all.len());
        for (i, c) in all.iter().enumerate() {
            let mut t = base.clone();
            (c.edit)(&mut t);
            validate_task(&t).unwrap();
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
        let c = Cell::new("x", CarSet::Train, "m", &o).unwrap();
        assert_eq!((c.kept, c.steps_to_loss), (0.5, 7.0));
        assert_eq!(c.cost.mean, 3.5);
    }
}
