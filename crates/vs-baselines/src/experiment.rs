//! The classical-baselines experiment: gain selection on the validation trajectories, then
//! the test trajectories with train and novel cars, for every variant; and its table.

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vs_sim::task::{TaskParams, Termination};

use crate::gains::{gain_grid, search_gains, GainSearch};
use crate::law::InteractionAt;
use crate::runner::{BatchTiming, ClassicalRollout, ClassicalRunner, Job};
use crate::sources::{Controller, Variant};
use crate::BaselineError;
use vs_protocol::{CarSet, EvalStats, FromInput, Progress, Seeds};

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
        return Err(BaselineError::empty("classical: no variants"));
    }
    if cfg.gains.is_empty() {
        return Err(BaselineError::empty("classical: no gains"));
    }
    if let Some(g) = cfg.gains.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(BaselineError::invalid(
            "gains",
            g,
            "every gain must be finite and >= 0",
        ));
    }
    if cfg.n_test == 0 || cfg.n_test > Seeds::N_TEST {
        return Err(BaselineError::invalid(
            "n_test",
            cfg.n_test,
            "test trajectories per car set must be in 1..=100",
        ));
    }
    if cfg.parallel == 0 {
        return Err(BaselineError::invalid(
            "parallel",
            "0",
            "need at least one task",
        ));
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

/// A finished run of exactly `cfg` in `dir` (its results.json), if there is one: a sweep of
/// classical cells reuses it (resume).
pub fn finished_classical(dir: &Path, cfg: &ClassicalConfig) -> Option<ClassicalResults> {
    std::fs::read_to_string(dir.join("results.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<ClassicalResults>(&t).ok())
        .filter(|r| r.config == *cfg)
}

/// One row of a sweep's merged classical table: one variant of one cell.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MergedRow {
    /// The cell's directory name.
    pub cell: String,
    pub variant: Variant,
    /// The variant's label, with the cell's other axes in parentheses when it has any.
    pub method: String,
    pub gain: Option<f64>,
    /// The chosen gain's validation cost (`None` for the zero action).
    pub validation: Option<EvalStats>,
    pub train_cars: EvalStats,
    pub novel_cars: EvalStats,
    pub train_failures: usize,
    pub novel_failures: usize,
    pub gains_tried: usize,
}

/// The merged rows of a classical sweep's finished cells `(name, other axes, config)`: each
/// cell's run in `cells_dir/<name>` of exactly its config ([`finished_classical`]), a row per
/// variant, in cell order; unfinished cells are left out.
pub fn merge_classical(
    cells: impl IntoIterator<Item = (String, String, ClassicalConfig)>,
    cells_dir: &Path,
) -> Vec<MergedRow> {
    let mut rows = Vec::new();
    for (cell, extra, cfg) in cells {
        let Some(res) = finished_classical(&cells_dir.join(&cell), &cfg) else {
            continue;
        };
        for r in res.rows {
            rows.push(MergedRow {
                cell: cell.clone(),
                variant: r.variant,
                method: if extra.is_empty() {
                    r.label
                } else {
                    format!("{} ({extra})", r.label)
                },
                gain: r.gain,
                validation: r.search.as_ref().map(|s| s.validation().clone()),
                gains_tried: r.search.as_ref().map_or(0, |s| s.points.len()),
                train_cars: r.train_cars,
                novel_cars: r.novel_cars,
                train_failures: r.train_summary.failures,
                novel_failures: r.novel_summary.failures,
            });
        }
    }
    rows
}

/// A sweep's merged classical table as markdown, in the shape of [`classical_markdown`]'s
/// cost table (method, chosen gain, validation cost, train and novel cars).
pub fn merged_markdown(rows: &[MergedRow]) -> String {
    let mut out = String::from(
        "### Classical visual servoing with ground-truth sources (IBVS, PBVS)\n\n\
         | method | (gain) | validation (train cars) | train cars | novel cars |\n\
         | --- | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            r.method,
            r.gain.map_or("—".to_string(), |g| format!("({g:.2})")),
            r.validation.as_ref().map_or("—".to_string(), fmt_cost),
            fmt_cost(&r.train_cars),
            fmt_cost(&r.novel_cars),
        ));
    }
    let n = rows
        .iter()
        .map(|r| r.train_cars.costs.len())
        .max()
        .unwrap_or(0);
    let nv = rows
        .iter()
        .filter_map(|r| r.validation.as_ref().map(|v| v.costs.len()))
        .max()
        .unwrap_or(0);
    out.push_str(&format!(
        "\nCells: mean ± standard error of the undiscounted trajectory cost over {n} test \
         trajectories per car set (lower is better). The gain (in parentheses) is the one \
         with the lowest mean cost on the {nv} validation trajectories (train cars); each \
         cell's results.md has its failures, blind and clipped steps and rates.\n"
    ));
    out
}

/// The merged rows as CSV, one line per row (empty fields where a row has no gain).
pub fn merged_csv(rows: &[MergedRow]) -> String {
    let mut out = String::from(
        "cell,variant,method,gain,validation_mean,validation_se,validation_n,train_mean,\
         train_se,train_n,novel_mean,novel_se,novel_n,train_failures,novel_failures,\
         gains_tried\n",
    );
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for r in rows {
        let v = r.validation.as_ref();
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{}\n",
            q(&r.cell),
            r.variant.id(),
            q(&r.method),
            r.gain.map(|g| g.to_string()).unwrap_or_default(),
            v.map_or(",,".to_string(), EvalStats::csv_fields),
            r.train_cars.csv_fields(),
            r.novel_cars.csv_fields(),
            r.train_failures,
            r.novel_failures,
            r.gains_tried,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gains::select_gain_by_costs;

    fn row(variant: Variant, search: Option<GainSearch>, train: f64) -> VariantResult {
        let stats = |m: f64| EvalStats::from_costs(vec![m - 1.0, m + 1.0]).unwrap();
        VariantResult {
            variant,
            label: variant.label().to_string(),
            gain: search.as_ref().map(GainSearch::gain),
            search,
            train_cars: stats(train),
            novel_cars: stats(train + 2.0),
            train_summary: RolloutSummary {
                failures: 1,
                ..Default::default()
            },
            novel_summary: RolloutSummary::default(),
            search_timing: None,
            test_timing: BatchTiming::default(),
        }
    }

    #[test]
    fn a_sweep_merges_the_finished_runs_of_exactly_their_configs() {
        let dir = std::env::temp_dir().join(format!("vs-classical-merge-{}", std::process::id()));
        let cfg = ClassicalConfig {
            gains: vec![0.5, 1.0],
            n_test: 2,
            ..Default::default()
        };
        let search = select_gain_by_costs(&cfg.gains, &[3.0, 3.0, 1.0, 2.0]).unwrap();
        let res = ClassicalResults {
            config: cfg.clone(),
            renderer: String::new(),
            rows: vec![
                row(Variant::Zero, None, 7.0),
                row(Variant::PbvsPose, Some(search), 0.05),
            ],
            wall_seconds: 1.0,
        };
        std::fs::create_dir_all(dir.join("a")).unwrap();
        let json = serde_json::to_string_pretty(&res).unwrap();
        std::fs::write(dir.join("a").join("results.json"), json).unwrap();
        assert_eq!(finished_classical(&dir.join("a"), &cfg), Some(res));
        let other = ClassicalConfig {
            n_test: 3,
            ..cfg.clone()
        };
        assert!(finished_classical(&dir.join("a"), &other).is_none());
        assert!(finished_classical(&dir.join("missing"), &cfg).is_none());

        let cells = [
            ("a".to_string(), "car_speed=2.5".to_string(), cfg.clone()),
            ("a".to_string(), String::new(), other),
            ("missing".to_string(), String::new(), cfg),
        ];
        let rows = merge_classical(cells, &dir);
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(rows.len(), 2, "only the run of its own config counts");
        assert_eq!(
            rows[1].method,
            format!("{} (car_speed=2.5)", Variant::PbvsPose.label())
        );
        assert_eq!((rows[1].gain, rows[1].gains_tried), (Some(1.0), 2));
        assert_eq!(rows[1].validation.as_ref().unwrap().mean, 1.5);
        assert_eq!((rows[0].gain, rows[0].train_failures), (None, 1));
        let md = merged_markdown(&rows);
        assert!(
            md.contains("| (1.00) | 1.50 ± 0.50 | 0.0500 ± 1.0000 | 2.05 ± 1.00 |"),
            "{md}"
        );
        assert!(md.contains("over 2 test trajectories") && md.contains("on the 2 validation"));
        let csv = merged_csv(&rows);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        // The zero row's fields hold no comma: one field per column.
        assert_eq!(lines[0].split(',').count(), lines[1].split(',').count());
        assert!(
            lines[1]
                .starts_with("\"a\",zero,\"zero action (car_speed=2.5)\",,,,,7,1,2,9,1,2,1,0,0"),
            "{csv}"
        );
    }
}
