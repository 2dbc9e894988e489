//! The classical-baselines experiment: gain selection on the validation trajectories, then
//! the test trajectories with train and novel cars, for every variant; and its table.

use std::time::Instant;

use serde::{Deserialize, Serialize};
use vs_sim::task::{TaskParams, Termination};

use crate::gains::{gain_grid, search_gains, GainSearch};
use crate::law::InteractionAt;
use crate::runner::{BatchTiming, ClassicalRollout, ClassicalRunner, Job};
use crate::sources::{Controller, Variant};
use crate::BaselineError;
use vs_protocol::{CarSet, EvalStats, Progress, Seeds};

/// Settings of the experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassicalConfig {
    pub task: TaskParams,
    /// Variants to run, in table order.
    pub variants: Vec<Variant>,
    /// Gains tried on the validation trajectories.
    pub gains: Vec<f64>,
    /// Test trajectories per car set (at most [`Seeds::N_TEST`]).
    pub n_test: usize,
    /// Tasks stepped and rendered together.
    pub parallel: usize,
    /// Where IBVS evaluates its interaction matrix.
    pub interaction: InteractionAt,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self {
            task: TaskParams::default(),
            variants: Variant::ALL.to_vec(),
            gains: gain_grid(0.05, 2.0, 0.05).unwrap_or_default(),
            n_test: Seeds::N_TEST,
            parallel: 32,
            interaction: InteractionAt::Mean,
        }
    }
}

/// What happened in a set of rollouts besides the cost.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RolloutSummary {
    /// Episodes that ended early (car too close or out of view).
    pub failures: usize,
    pub too_close: usize,
    pub out_of_view: usize,
    pub steps: usize,
    /// Steps without a visible car box (zero action).
    pub blind_steps: usize,
    /// Steps whose action was clipped to the box.
    pub clipped_steps: usize,
}

impl RolloutSummary {
    pub fn of(rollouts: &[ClassicalRollout]) -> Self {
        let mut s = Self::default();
        for r in rollouts {
            match r.termination {
                Some(Termination::TooClose) => s.too_close += 1,
                Some(Termination::OutOfView) => s.out_of_view += 1,
                _ => {}
            }
            s.steps += r.steps;
            s.blind_steps += r.blind_steps;
            s.clipped_steps += r.clipped_steps;
        }
        s.failures = s.too_close + s.out_of_view;
        s
    }
}

/// One row of the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantResult {
    pub variant: Variant,
    pub label: String,
    /// The validation cost of every gain (`None` for the zero action).
    pub search: Option<GainSearch>,
    /// The chosen gain.
    pub gain: Option<f64>,
    pub train_cars: EvalStats,
    pub novel_cars: EvalStats,
    pub train_summary: RolloutSummary,
    pub novel_summary: RolloutSummary,
    pub search_timing: Option<BatchTiming>,
    /// Timing of the test batch (train and novel cars together).
    pub test_timing: BatchTiming,
}

/// Everything the experiment produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassicalResults {
    pub config: ClassicalConfig,
    /// The rendering adapter (e.g. lavapipe).
    pub renderer: String,
    pub rows: Vec<VariantResult>,
    pub wall_seconds: f64,
}

/// Check the configuration.
pub fn validate_config(cfg: &ClassicalConfig) -> Result<(), BaselineError> {
    if cfg.variants.is_empty() {
        return Err(BaselineError::Empty("classical: no variants"));
    }
    if cfg.gains.is_empty() {
        return Err(BaselineError::Empty("classical: no gains"));
    }
    if let Some(g) = cfg.gains.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(BaselineError::InvalidParam {
            name: "gains",
            value: g.to_string(),
            reason: "every gain must be finite and >= 0",
        });
    }
    if cfg.n_test == 0 || cfg.n_test > Seeds::N_TEST {
        return Err(BaselineError::InvalidParam {
            name: "n_test",
            value: cfg.n_test.to_string(),
            reason: "test trajectories per car set must be in 1..=100",
        });
    }
    if cfg.parallel == 0 {
        return Err(BaselineError::InvalidParam {
            name: "parallel",
            value: "0".into(),
            reason: "need at least one task",
        });
    }
    Ok(())
}

/// Run the experiment: per variant, gain selection on [`Seeds::validation`], then the
/// first `n_test` of [`Seeds::test`] with train and with novel cars.
pub fn run_classical(
    cfg: &ClassicalConfig,
    progress: Progress,
) -> Result<ClassicalResults, BaselineError> {
    validate_config(cfg)?;
    let start = Instant::now();
    let mut runner = ClassicalRunner::new(cfg.task.clone(), cfg.parallel)?;
    runner.set_progress(progress);
    let validation = Seeds::validation();
    let train: Vec<_> = Seeds::test(CarSet::Train)
        .into_iter()
        .take(cfg.n_test)
        .collect();
    let novel: Vec<_> = Seeds::test(CarSet::Novel)
        .into_iter()
        .take(cfg.n_test)
        .collect();
    let mut rows = Vec::with_capacity(cfg.variants.len());
    for &variant in &cfg.variants {
        if progress == Progress::Bar {
            eprintln!("{}: {}", variant.id(), variant.label());
        }
        let (search, search_timing) = if variant.has_gain() {
            let (s, t) = search_gains(
                &mut runner,
                variant,
                cfg.interaction,
                &cfg.gains,
                &validation,
            )?;
            (Some(s), Some(t))
        } else {
            (None, None)
        };
        let gain = search.as_ref().map(GainSearch::gain);
        let controller = Controller {
            variant,
            gain: gain.unwrap_or(0.0),
            interaction: cfg.interaction,
        };
        let jobs: Vec<Job> = train
            .iter()
            .chain(&novel)
            .map(|&episode| Job {
                episode,
                controller,
            })
            .collect();
        let (rollouts, test_timing) = runner.run(&jobs, "test")?;
        let (tr, nv) = rollouts.split_at(train.len());
        let stats = |r: &[ClassicalRollout]| {
            EvalStats::from_costs(r.iter().map(|x| x.total_cost).collect())
        };
        rows.push(VariantResult {
            variant,
            label: variant.label().to_string(),
            search,
            gain,
            train_cars: stats(tr)?,
            novel_cars: stats(nv)?,
            train_summary: RolloutSummary::of(tr),
            novel_summary: RolloutSummary::of(nv),
            search_timing,
            test_timing,
        });
    }
    Ok(ClassicalResults {
        config: cfg.clone(),
        renderer: runner.renderer_info().to_string(),
        rows,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// mean ± s.e. with 2 decimals, or 4 when the mean is below 0.1 (as the paper's PBVS table).
pub fn fmt_cost(s: &EvalStats) -> String {
    if s.mean.abs() < 0.1 {
        format!("{:.4} ± {:.4}", s.mean, s.stderr)
    } else {
        format!("{:.2} ± {:.2}", s.mean, s.stderr)
    }
}

fn fmt_rate(r: f64) -> String {
    if r >= 1e5 {
        format!("{:.2e}", r)
    } else {
        format!("{r:.0}")
    }
}

/// The results as markdown: the cost table in the shape of the project's results.md
/// (chosen gain in parentheses as in the paper, train and novel cars, rates), then the
/// failures and how often the sources were blind or the laws saturated.
pub fn classical_markdown(res: &ClassicalResults) -> String {
    let cfg = &res.config;
    let mut out = String::new();
    out.push_str("### Classical visual servoing with ground-truth sources (IBVS, PBVS)\n\n");
    out.push_str(
        "| method | (gain) | validation (train cars) | train cars | novel cars | controller steps/s | steps/s with rendering |\n",
    );
    out.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for r in &res.rows {
        let gain = r.gain.map_or("—".to_string(), |g| format!("({g:.2})"));
        let val = r
            .search
            .as_ref()
            .map_or("—".to_string(), |s| fmt_cost(s.validation()));
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            r.label,
            gain,
            val,
            fmt_cost(&r.train_cars),
            fmt_cost(&r.novel_cars),
            fmt_rate(r.test_timing.controller_rate()),
            fmt_rate(r.test_timing.rate_with_rendering()),
        ));
    }
    let (lo, hi) = (
        cfg.gains.iter().copied().fold(f64::INFINITY, f64::min),
        cfg.gains.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    out.push_str(&format!(
        "\nCells: mean ± standard error of the undiscounted trajectory cost over {} test \
         trajectories per car set (lower is better). The gain (in parentheses) is the one \
         of {} gains in [{lo}, {hi}] with the lowest mean cost on the {} validation \
         trajectories (train cars). Controller steps/s: the source (for IBVS including the \
         box from the instance-id image) and the law alone, one thread; with rendering: \
         the whole loop (car, quad, physics, batched rendering, ground truth, control) \
         with {} tasks in parallel on {}. IBVS corner depths: the \
         car origin's ground-truth depth; interaction matrix: {} (--interaction).\n\n",
        cfg.n_test,
        cfg.gains.len(),
        Seeds::N_VALIDATION,
        cfg.parallel,
        if res.renderer.is_empty() {
            "this machine"
        } else {
            &res.renderer
        },
        cfg.interaction.id(),
    ));
    out.push_str(
        "| method | failures (train / novel) | blind steps | clipped steps |\n| --- | ---: | ---: | ---: |\n",
    );
    for r in &res.rows {
        let (a, b) = (&r.train_summary, &r.novel_summary);
        let steps = (a.steps + b.steps).max(1) as f64;
        out.push_str(&format!(
            "| {} | {} / {} | {:.1}% | {:.1}% |\n",
            r.label,
            a.failures,
            b.failures,
            100.0 * (a.blind_steps + b.blind_steps) as f64 / steps,
            100.0 * (a.clipped_steps + b.clipped_steps) as f64 / steps,
        ));
    }
    out.push_str(&format!(
        "\nFailures: test episodes that ended early (car closer than {} m or out of view). \
         Blind: steps without a visible car pixel (the box sources output zero). Clipped: \
         steps whose action left the box [-1, 1]^4. Wall time {:.0} s.\n",
        cfg.task.min_distance, res.wall_seconds
    ));
    out
}
