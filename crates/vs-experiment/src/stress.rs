//! The stress suite (issue 36, `fqi stress RUN_DIR`): a run's servo flown outside the
//! paper's condition.
//!
//! Each [`Condition`] is the run's task with one knob changed (car speed, action delay,
//! image noise, exposure, desired camera height; [`conditions`] is the fixed list). On each
//! condition and car set, on the first `n_test` test episodes, [`run_stress`] flies
//!
//! * `served`: the servo the run's `servo.json` serves, on the run's model;
//! * `paper`: the paper's servo on the same model (theta = 1, [`ServoSpec::paper`]);
//! * `zero`: the zero action;
//! * `ibvs-gt-box`: IBVS on the corners of the ground-truth box ([`GroundTruthIbvs`], the
//!   law and runner of vs-baselines, at the gain `baselines classical` selected, 1.30);
//! * and any further [`StressMethod`] a caller adds ([`run_stress_with`]).
//!
//! IBVS on OpenCV trackers (`ibvs-kcf`, `ibvs-csrt`) runs in Python
//! (`python -m vservo.baselines stress`) on the same conditions ([`plan`]: the edited tasks
//! and the episodes) and joins the same report through [`add_cells`], which computes its
//! cells' statistics here.
//!
//! The learned servos and the zero action run through [`SimSource`] (the project's one
//! episode loop, as the pipeline's evaluation does); each cell keeps the mean cost ± s.e.
//! ([`EvalStats`]), the share of episodes that keep the car in view to the horizon, and the
//! mean number of steps until the car is lost (the horizon when never). An episode "keeps the
//! car" when it runs to the horizon T; one that fails exactly on step T counts as kept (the
//! rollout's costs cannot tell the two apart, its terminal factor being 1 there).
//!
//! Resume: an existing `RUN_DIR/stress.json` is read first and its cells (condition x car
//! set x method) are kept when they were flown on the same episodes (the first n test
//! episodes: the same n) and, for the IBVS columns, at the same gain; only missing cells fly,
//! and the merged report is written (conditions in [`conditions`]' order, methods in
//! [`METHOD_ORDER`]). Each cell's n is its own (`cost.costs`), so trackers may fly fewer.
//!
//! Writes `RUN_DIR/stress.md` and `RUN_DIR/stress.json` ([`StressReport`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use vs_baselines::law::InteractionAt;
use vs_baselines::runner::ClassicalRunner;
use vs_baselines::sources::{Controller, Variant};
use vs_dynamics::bundle::{BundleServo, ServoBundle};
use vs_dynamics::servo::{BoxMode, Theta};
use vs_dynamics::ServoSpec;
use vs_fqi::rollout::{PolicySpec, Rollout, RolloutSource};
use vs_protocol::{CarSet, Episode, EvalStats, Progress, Seeds};
use vs_sim::stress::StressParams;
use vs_sim::task::{TaskParams, Termination};

use crate::artifacts::open_extractor;
use crate::config::RunConfig;
use crate::sim_source::SimSource;
use crate::validate::{validate_task, ConfigError};

/// The report's file names in the run directory.
pub const STRESS_MD: &str = "stress.md";
pub const STRESS_JSON: &str = "stress.json";

/// IBVS on the corners of the ground-truth box: the gain `baselines classical` selected on
/// validation (docs/results.md: 1.30).
pub const IBVS_GAIN: f64 = 1.30;
/// The ground-truth-box IBVS column.
pub const IBVS_GT_BOX: &str = "ibvs-gt-box";
/// The report's column order; a method not listed comes after these, by name.
pub const METHOD_ORDER: [&str; 6] = [
    "served",
    "paper",
    "zero",
    IBVS_GT_BOX,
    "ibvs-kcf",
    "ibvs-csrt",
];

/// One stress condition: the run's task with `edit` applied.
#[derive(Clone, Copy, Debug)]
pub struct Condition {
    /// Short name (the report's row).
    pub name: &'static str,
    /// What changes, in words.
    pub what: &'static str,
    pub edit: fn(&mut TaskParams),
}

impl Condition {
    /// `base` (a run's task) under this condition, checked as a run config's task is.
    pub fn task_of(&self, base: &TaskParams) -> Result<TaskParams> {
        let mut task = base.clone();
        (self.edit)(&mut task);
        validate_task(&task).with_context(|| format!("stress condition {}", self.name))?;
        Ok(task)
    }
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
        Condition {
            name: "traffic-8",
            what: "8 distractor cars around the target, from its car set (task.stress.traffic = 8)",
            edit: |t| stress(t, |s| s.traffic = 8),
        },
    ]
}

/// The conditions named in `only` (empty: all), in [`conditions`]' order; an unknown name is
/// an error naming the valid ones.
pub fn select_conditions(only: &[String]) -> Result<Vec<Condition>> {
    let all = conditions();
    for name in only {
        if !all.iter().any(|c| c.name == name) {
            let valid = all.iter().map(|c| c.name).collect::<Vec<_>>().join(", ");
            return Err(anyhow::Error::new(ConfigError {
                key: "conditions".into(),
                value: name.clone(),
                valid: valid.clone(),
            })
            .context(format!("unknown stress condition {name:?}")));
        }
    }
    Ok(all
        .into_iter()
        .filter(|c| only.is_empty() || only.iter().any(|n| n == c.name))
        .collect())
}

fn check_n_test(n_test: usize) -> Result<()> {
    if !(1..=Seeds::N_TEST).contains(&n_test) {
        return Err(anyhow::Error::new(ConfigError {
            key: "n_test".into(),
            value: n_test.to_string(),
            valid: format!(
                "1..={} (the protocol's test episodes per car set)",
                Seeds::N_TEST
            ),
        })
        .context("invalid n_test"));
    }
    Ok(())
}

/// The episodes of a cell of `n` episodes: the first `n` test episodes of `cars`.
pub fn cell_episodes(cars: CarSet, n: usize) -> Vec<Episode> {
    Seeds::test(cars).into_iter().take(n).collect()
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

/// A method flown on every condition besides the run's servos.
pub trait StressMethod {
    /// The report's column name.
    fn name(&self) -> String;
    /// The gain its cells record (resume flies a cell again at another gain).
    fn gain(&self) -> Option<f64> {
        None
    }
    /// Run the method once from each episode under `task`; outcomes in episode order.
    fn run(&mut self, task: &TaskParams, episodes: &[Episode]) -> Result<Vec<Outcome>>;
}

/// IBVS on the corners of the ground-truth box, interaction matrix at the mean of current
/// and goal, run by vs-baselines' own [`ClassicalRunner`] (the project's one episode loop).
pub struct GroundTruthIbvs {
    pub controller: Controller,
    pub parallel: usize,
    pub progress: Progress,
    /// The runner of the last task flown (reused while the task stays the same).
    runner: Option<(TaskParams, ClassicalRunner)>,
}

impl GroundTruthIbvs {
    pub fn new(gain: f64, parallel: usize, progress: Progress) -> Self {
        Self {
            controller: Controller {
                variant: Variant::IbvsBbox,
                gain,
                interaction: InteractionAt::Mean,
            },
            parallel,
            progress,
            runner: None,
        }
    }
}

impl StressMethod for GroundTruthIbvs {
    fn name(&self) -> String {
        IBVS_GT_BOX.into()
    }

    fn gain(&self) -> Option<f64> {
        Some(self.controller.gain)
    }

    fn run(&mut self, task: &TaskParams, episodes: &[Episode]) -> Result<Vec<Outcome>> {
        if self.runner.as_ref().is_none_or(|(t, _)| t != task) {
            let mut r = ClassicalRunner::new(task.clone(), self.parallel)
                .map_err(|e| anyhow!("IBVS: {e}"))?;
            r.set_progress(self.progress);
            self.runner = Some((task.clone(), r));
        }
        let (_, runner) = self.runner.as_mut().expect("just set");
        let (_, rollouts, _) = runner
            .evaluate(&self.controller, episodes, "IBVS")
            .map_err(|e| anyhow!("IBVS: {e}"))?;
        Ok(rollouts
            .iter()
            .map(|r| Outcome {
                cost: r.total_cost,
                steps: r.steps,
                kept: r.termination == Some(Termination::Horizon),
            })
            .collect())
    }
}

/// One (condition, car set, method) cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub condition: String,
    pub cars: CarSet,
    pub method: String,
    /// Mean trajectory cost ± standard error (with every episode's cost: the cell's n is
    /// their number, its episodes the first n test episodes of `cars`).
    pub cost: EvalStats,
    /// Share of episodes that keep the car in view to the horizon.
    pub kept: f64,
    /// Mean steps until the car is lost (the horizon for an episode that keeps it).
    pub steps_to_loss: f64,
    /// The IBVS gain the cell was flown at (None for the learned servos and the zero action;
    /// absent in reports written before it existed, where `ibvs-gt-box` flew at
    /// [`IBVS_GAIN`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
}

impl Cell {
    /// The cell of `outcomes` (in episode order; at least one).
    pub fn new(
        condition: &str,
        cars: CarSet,
        method: &str,
        gain: Option<f64>,
        outcomes: &[Outcome],
    ) -> Result<Self> {
        let n = outcomes.len() as f64;
        Ok(Self {
            condition: condition.into(),
            cars,
            method: method.into(),
            cost: EvalStats::from_costs(outcomes.iter().map(|o| o.cost).collect())
                .with_context(|| format!("cell {condition} / {cars} cars / {method}"))?,
            kept: outcomes.iter().filter(|o| o.kept).count() as f64 / n,
            steps_to_loss: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / n,
            gain,
        })
    }

    /// Test episodes the cell was flown on.
    pub fn n(&self) -> usize {
        self.cost.costs.len()
    }

    /// The gain the cell was flown at, reading a report older than the `gain` field.
    fn flown_gain(&self) -> Option<f64> {
        match self.gain {
            None if self.method == IBVS_GT_BOX => Some(IBVS_GAIN),
            g => g,
        }
    }

    fn key(&self) -> (usize, usize, usize, String) {
        let c = conditions()
            .iter()
            .position(|c| c.name == self.condition)
            .unwrap_or(usize::MAX);
        let s = CarSet::ALL
            .iter()
            .position(|&s| s == self.cars)
            .unwrap_or(usize::MAX);
        (c, s, method_rank(&self.method), self.method.clone())
    }
}

fn method_rank(m: &str) -> usize {
    METHOD_ORDER
        .iter()
        .position(|x| *x == m)
        .unwrap_or(METHOD_ORDER.len())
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
    /// Test episodes per car set of the last `fqi stress` (a cell flown on another number
    /// says so in stress.md).
    pub n_test: usize,
    pub horizon: usize,
    pub conditions: Vec<ConditionInfo>,
    /// Column order.
    pub methods: Vec<String>,
    pub cells: Vec<Cell>,
    /// Seconds of the last `fqi stress` call, plus those of the cells added since.
    pub seconds: f64,
}

impl StressReport {
    /// The cell of (condition, car set, method), if the report has one.
    pub fn cell(&self, condition: &str, cars: CarSet, method: &str) -> Option<&Cell> {
        self.cells
            .iter()
            .find(|x| x.condition == condition && x.cars == cars && x.method == method)
    }

    /// The cell of (condition, car set, method) when it was flown on `n` episodes at `gain`;
    /// a cell that exists with another n or gain is not, and says so on stderr.
    pub fn reusable(
        &self,
        condition: &str,
        cars: CarSet,
        method: &str,
        n: usize,
        gain: Option<f64>,
    ) -> Option<&Cell> {
        let c = self.cell(condition, cars, method)?;
        let why = if c.n() != n {
            format!("{} episodes there, {n} asked", c.n())
        } else if c.flown_gain() != gain {
            format!("gain {:?} there, {gain:?} asked", c.flown_gain())
        } else {
            return Some(c);
        };
        eprintln!(
            "stress: flying {condition} / {} cars / {method} again ({why})",
            cars.name()
        );
        None
    }

    /// Put `new` cells into the report (replacing those of the same condition, car set and
    /// method) and order conditions, methods and cells.
    pub fn merge(&mut self, new: Vec<Cell>) {
        for c in new {
            self.cells.retain(|x| {
                !(x.condition == c.condition && x.cars == c.cars && x.method == c.method)
            });
            self.cells.push(c);
        }
        self.cells.sort_by_key(Cell::key);
        self.conditions = conditions()
            .iter()
            .filter(|c| self.cells.iter().any(|x| x.condition == c.name))
            .map(|c| ConditionInfo {
                name: c.name.into(),
                what: c.what.into(),
            })
            .collect();
        let mut methods: Vec<String> = Vec::new();
        for c in &self.cells {
            if !methods.contains(&c.method) {
                methods.push(c.method.clone());
            }
        }
        methods.sort_by_key(|m| (method_rank(m), m.clone()));
        self.methods = methods;
    }
}

/// The report in `run_dir/stress.json`, if there is one (an unreadable one is an error, so
/// that a long stress run's cells are never overwritten by mistake).
pub fn read_report(run_dir: &Path) -> Result<Option<StressReport>> {
    let path = run_dir.join(STRESS_JSON);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let r = serde_json::from_str(&text).with_context(|| {
        format!(
            "reading {} (move it away to start the stress report afresh)",
            path.display()
        )
    })?;
    Ok(Some(r))
}

/// The existing report of the run (kept when it is of the same served method and horizon;
/// otherwise set aside with a note on stderr), or an empty one.
fn base_report(
    run_dir: &Path,
    served: &str,
    horizon: usize,
    n_test: usize,
) -> Result<StressReport> {
    let empty = StressReport {
        run_dir: run_dir.to_path_buf(),
        served: served.into(),
        n_test,
        horizon,
        conditions: vec![],
        methods: vec![],
        cells: vec![],
        seconds: 0.0,
    };
    Ok(match read_report(run_dir)? {
        Some(r) if r.served == served && r.horizon == horizon => StressReport {
            run_dir: run_dir.to_path_buf(),
            n_test,
            ..r
        },
        Some(r) => {
            eprintln!(
                "stress: {} was of served {:?}, horizon {}; the run now serves {served:?},                  horizon {horizon}: flying every cell again",
                run_dir.join(STRESS_JSON).display(),
                r.served,
                r.horizon
            );
            empty
        }
        None => empty,
    })
}

/// Options of a stress run.
#[derive(Clone, Debug)]
pub struct StressOptions {
    /// Test episodes per car set (1..=100).
    pub n_test: usize,
    /// Only these conditions (by name); empty: all of [`conditions`].
    pub only: Vec<String>,
    /// Ground-truth-box IBVS's gain.
    pub ibvs_gain: f64,
    pub progress: Progress,
}

impl Default for StressOptions {
    fn default() -> Self {
        Self {
            n_test: Seeds::N_TEST,
            only: vec![],
            ibvs_gain: IBVS_GAIN,
            progress: Progress::Bar,
        }
    }
}

/// Fly the run in `run_dir` (served, paper, zero, ibvs-gt-box) on the chosen conditions,
/// keeping the cells of an existing stress.json that fit, and write `stress.md` /
/// `stress.json` there.
pub fn run_stress(run_dir: &Path, opts: &StressOptions) -> Result<StressReport> {
    run_stress_with(run_dir, opts, &mut [])
}

/// [`run_stress`] with `extra` methods beside ground-truth-box IBVS.
pub fn run_stress_with(
    run_dir: &Path,
    opts: &StressOptions,
    extra: &mut [&mut dyn StressMethod],
) -> Result<StressReport> {
    let start = Instant::now();
    check_n_test(opts.n_test)?;
    if !(opts.ibvs_gain.is_finite() && opts.ibvs_gain > 0.0) {
        return Err(anyhow::Error::new(ConfigError {
            key: "ibvs_gain".into(),
            value: opts.ibvs_gain.to_string(),
            valid: "a finite gain > 0".into(),
        }));
    }
    let chosen = select_conditions(&opts.only)?;
    let cfg_path = run_dir.join("config.toml");
    let cfg = RunConfig::from_file(&cfg_path)
        .with_context(|| format!("reading the run's config {}", cfg_path.display()))?;
    let served = BundleServo::open(run_dir, None)
        .with_context(|| format!("opening the servo of {}", run_dir.display()))?;
    let n_cl = served.model.dynamics.n_cl();
    let served_name = served.bundle.serve.clone();
    let mut report = base_report(run_dir, &served_name, cfg.task.horizon, opts.n_test)?;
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
        ("zero", paper, PolicySpec::Zero),
    ];
    let mut ibvs = GroundTruthIbvs::new(opts.ibvs_gain, cfg.parallel, opts.progress);
    let mut others: Vec<&mut dyn StressMethod> = vec![&mut ibvs];
    others.extend(extra.iter_mut().map(|m| &mut **m));
    let n = opts.n_test;
    let mut extractor = None;
    let (mut flown, mut kept) = (0usize, 0usize);
    for c in &chosen {
        let task = c.task_of(&cfg.task)?;
        let missing = |method: &str, gain: Option<f64>| {
            CarSet::ALL
                .into_iter()
                .filter(|&cars| report.reusable(c.name, cars, method, n, gain).is_none())
                .collect::<Vec<_>>()
        };
        let mut new = Vec::new();
        let learned_todo: Vec<_> = learned
            .iter()
            .map(|(name, _, _)| missing(name, None))
            .collect();
        if learned_todo.iter().any(|t| !t.is_empty()) {
            if extractor.is_none() {
                extractor = Some(open_extractor(&cfg)?);
            }
            let mut src = SimSource::new(
                task.clone(),
                cfg.parallel,
                &served.model,
                extractor.take().expect("the extractor is handed back"),
            )?;
            src.set_progress(opts.progress);
            for ((name, spec, policy), todo) in learned.iter().zip(&learned_todo) {
                src.set_servo(*spec)?;
                for &cars in todo {
                    let episodes = cell_episodes(cars, n);
                    let rollouts = src.rollouts(policy, 0.0, 0, &episodes, false)?;
                    let out: Vec<Outcome> = rollouts
                        .iter()
                        .map(|r| Outcome::of_rollout(r, task.horizon))
                        .collect();
                    new.push(Cell::new(c.name, cars, name, None, &out)?);
                }
            }
            extractor = Some(src.into_extractor());
        }
        for m in others.iter_mut() {
            let (name, gain) = (m.name(), m.gain());
            for cars in missing(&name, gain) {
                let episodes = cell_episodes(cars, n);
                let out = m.run(&task, &episodes)?;
                if out.len() != episodes.len() {
                    bail!("{name} ran {} of {} episodes", out.len(), episodes.len());
                }
                new.push(Cell::new(c.name, cars, &name, gain, &out)?);
            }
        }
        let total = CarSet::ALL.len() * (learned.len() + others.len());
        flown += new.len();
        kept += total - new.len();
        if opts.progress == Progress::Bar {
            eprintln!(
                "{:>10}: {} cells flown, {} kept from {}",
                c.name,
                new.len(),
                total - new.len(),
                STRESS_JSON
            );
        }
        report.merge(new);
        // Written after each condition: an interrupted run resumes from here.
        report.seconds = start.elapsed().as_secs_f64();
        write_report(run_dir, &report)?;
    }
    if opts.progress == Progress::Bar {
        eprintln!("stress: {flown} cells flown, {kept} kept");
    }
    report.seconds = start.elapsed().as_secs_f64();
    write_report(run_dir, &report)?;
    Ok(report)
}

/// A condition of a [`StressPlan`]: its name, what changes and the run's task with it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlannedCondition {
    pub name: String,
    pub what: String,
    pub task: TaskParams,
    /// The car sets whose cell of the planned method is still to fly.
    pub todo: Vec<CarSet>,
}

/// What a method flown outside Rust (the OpenCV trackers) needs to join the report: the
/// conditions as the run's tasks, the episodes and the cells still missing.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StressPlan {
    pub run_dir: PathBuf,
    pub method: String,
    pub n_test: usize,
    pub gain: Option<f64>,
    pub horizon: usize,
    /// The cells' episodes per car set (the first n_test test episodes).
    pub episodes: Vec<Episode>,
    pub conditions: Vec<PlannedCondition>,
}

/// The plan of `method` at `gain` on `n_test` episodes on the conditions `only` (empty: all)
/// of the run in `run_dir`: the cells already in its stress.json with that n and gain are
/// not to fly again.
pub fn plan(
    run_dir: &Path,
    method: &str,
    n_test: usize,
    gain: Option<f64>,
    only: &[String],
) -> Result<StressPlan> {
    check_n_test(n_test)?;
    let chosen = select_conditions(only)?;
    let cfg_path = run_dir.join("config.toml");
    let cfg = RunConfig::from_file(&cfg_path)
        .with_context(|| format!("reading the run's config {}", cfg_path.display()))?;
    let report = read_report(run_dir)?;
    let mut conds = Vec::new();
    for c in &chosen {
        let task = c.task_of(&cfg.task)?;
        let todo = CarSet::ALL
            .into_iter()
            .filter(|&cars| {
                report
                    .as_ref()
                    .and_then(|r| r.reusable(c.name, cars, method, n_test, gain))
                    .is_none()
            })
            .collect();
        conds.push(PlannedCondition {
            name: c.name.into(),
            what: c.what.into(),
            task,
            todo,
        });
    }
    Ok(StressPlan {
        run_dir: run_dir.to_path_buf(),
        method: method.into(),
        n_test,
        gain,
        horizon: cfg.task.horizon,
        episodes: CarSet::ALL
            .into_iter()
            .flat_map(|cars| cell_episodes(cars, n_test))
            .collect(),
        conditions: conds,
    })
}

/// Cells flown outside Rust: per episode, in the order of [`cell_episodes`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FlownCell {
    pub condition: String,
    pub cars: CarSet,
    pub method: String,
    #[serde(default)]
    pub gain: Option<f64>,
    pub outcomes: Vec<Outcome>,
}

/// Merge `cells` flown outside Rust into the run's stress.json (created when there is none)
/// and re-write stress.md. The learned columns' names are refused (they fly in Rust only).
pub fn add_cells(run_dir: &Path, cells: Vec<FlownCell>) -> Result<StressReport> {
    let start = Instant::now();
    let known = conditions();
    let mut new = Vec::new();
    for c in &cells {
        if !known.iter().any(|k| k.name == c.condition) {
            select_conditions(std::slice::from_ref(&c.condition))?;
        }
        if ["served", "paper", "zero", IBVS_GT_BOX].contains(&c.method.as_str()) {
            return Err(anyhow::Error::new(ConfigError {
                key: "method".into(),
                value: c.method.clone(),
                valid: "a method other than served, paper, zero and ibvs-gt-box (fqi stress                         flies those)"
                    .into(),
            }));
        }
        if c.outcomes.is_empty() || c.outcomes.len() > Seeds::N_TEST {
            check_n_test(c.outcomes.len())?;
        }
        new.push(Cell::new(
            &c.condition,
            c.cars,
            &c.method,
            c.gain,
            &c.outcomes,
        )?);
    }
    let cfg_path = run_dir.join("config.toml");
    let cfg = RunConfig::from_file(&cfg_path)
        .with_context(|| format!("reading the run's config {}", cfg_path.display()))?;
    let mut report = match read_report(run_dir)? {
        Some(r) => r,
        None => {
            let bundle = ServoBundle::load(run_dir)
                .with_context(|| format!("opening the servo of {}", run_dir.display()))?;
            let n = new.first().map_or(Seeds::N_TEST, Cell::n);
            base_report(run_dir, &bundle.serve, cfg.task.horizon, n)?
        }
    };
    let seconds = report.seconds;
    report.merge(new);
    report.seconds = seconds + start.elapsed().as_secs_f64();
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
    let gains: Vec<String> = r
        .methods
        .iter()
        .filter_map(|m| {
            let mut g: Vec<f64> = r
                .cells
                .iter()
                .filter(|c| &c.method == m)
                .filter_map(Cell::flown_gain)
                .collect();
            g.sort_by(f64::total_cmp);
            g.dedup();
            (!g.is_empty()).then(|| {
                let g: Vec<String> = g.iter().map(|g| format!("{g:.2}")).collect();
                format!("{m} at gain {}", g.join(" / "))
            })
        })
        .collect();
    let mut s = format!(
        "# Stress conditions\n\nRun {}: `served` is its servo ({}), `paper` the paper's servo \
         (theta = 1, clip) on the same model, `zero` the zero action, `ibvs-gt-box` IBVS on \
         the corners of the ground-truth box, `ibvs-kcf` / `ibvs-csrt` IBVS on an OpenCV \
         tracker's box (`python -m vservo.baselines stress`){}. {} test episodes per car set \
         (the first n of the protocol's test episodes; a cell flown on another n says \
         `(n = ...)`), horizon {}. Each cell: mean cost ± s.e. / share of episodes that keep \
         the car in view to the horizon / mean steps until the car is lost (the horizon when \
         never).\n\n",
        r.run_dir.display(),
        r.served,
        if gains.is_empty() {
            String::new()
        } else {
            format!("; {}", gains.join(", "))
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
                match r.cell(&c.name, cars, m) {
                    Some(x) => {
                        s += &format!(
                            " {} / {:.0}% / {:.1}{} |",
                            fmt_cost(&x.cost),
                            100.0 * x.kept,
                            x.steps_to_loss,
                            if x.n() == r.n_test {
                                String::new()
                            } else {
                                format!(" (n = {})", x.n())
                            }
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
