//! `fqi diagnose RUN_DIR` (and `vservo.diagnose`): why FQI learned what it did, read back from
//! a finished run directory. One row per sampling iteration: the validation cost of the theta
//! it started from, the samples' Bellman error split into failure and other transitions, the
//! action-dependent share of Q's variance, the Monte-Carlo correlation of Q's
//! action-dependent part with the observed returns, alpha and b ([`vs_fqi::diagnose`]); and a
//! plot of validation cost per iteration with the chosen theta marked.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::pipeline::RunResults;
use vs_fqi::fqi::{best_index, IterationRecord};

/// One sampling iteration (the last row: the final theta, validated only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticRow {
    pub sampling_iter: usize,
    /// Validation mean cost (and standard error) of the theta this iteration started from
    /// (none when FQI selects on its rollouts).
    pub validation: Option<f64>,
    pub validation_stderr: Option<f64>,
    /// What the selection compared: the validation cost, or the rollouts' mean cost.
    pub score: f64,
    /// The protocol picked this theta.
    pub chosen: bool,
    /// Mean total cost of the noisy training rollouts.
    pub train_mean_cost: Option<f64>,
    /// Everything else is None for the final row (no samples after it).
    pub diagnostics: Option<vs_fqi::diagnose::FqiDiagnostics>,
}

/// The rows of a run's FQI history.
pub fn rows(history: &[IterationRecord]) -> Vec<DiagnosticRow> {
    let best = best_index(history);
    history
        .iter()
        .enumerate()
        .map(|(i, r)| DiagnosticRow {
            sampling_iter: r.sampling_iter,
            validation: r.validation.as_ref().map(|v| v.mean),
            validation_stderr: r.validation.as_ref().map(|v| v.stderr),
            score: vs_fqi::fqi::selection_score(r),
            chosen: i == best,
            train_mean_cost: r.train_mean_cost,
            diagnostics: r.diagnostics.clone(),
        })
        .collect()
}

/// The rows as a markdown table.
pub fn markdown(rows: &[DiagnosticRow]) -> String {
    let mut out = String::from(
        "| s | validation | train rollouts | failures / samples | Bellman RMS failure / other | failure share of sq. error | action share of Var Q | MC corr. | alpha | b |\n\
         | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        let mark = if r.chosen { " (chosen)" } else { "" };
        match (r.validation, r.validation_stderr) {
            (Some(v), Some(e)) => {
                out.push_str(&format!("| {} | {v:.3} ± {e:.3}{mark} |", r.sampling_iter))
            }
            _ => out.push_str(&format!("| {} | —{mark} |", r.sampling_iter)),
        }
        match (&r.diagnostics, r.train_mean_cost) {
            (Some(d), Some(c)) => out.push_str(&format!(
                " {c:.2} | {} / {} | {:.3} / {:.3} | {:.1}% | {:.1}% | {:.3} | {:.4} | {:.3} |\n",
                d.n_failures,
                d.n_samples,
                d.bellman_rmse_failure,
                d.bellman_rmse_other,
                100.0 * d.bellman_failure_share,
                100.0 * d.action_share,
                d.mc_correlation,
                d.alpha,
                d.b
            )),
            _ => out.push_str(" — | — | — | — | — | — | — | — |\n"),
        }
    }
    out
}

/// Read `dir/results.json`, write `dir/fqi-diagnostics.png` and return the rows and their
/// table.
pub fn diagnose_run(dir: &Path) -> Result<(Vec<DiagnosticRow>, String, PathBuf)> {
    let path = dir.join("results.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (a finished run directory of `fqi`)",
            path.display()
        )
    })?;
    let res: RunResults = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a results file this build reads", path.display()))?;
    let Some(fqi) = res
        .results
        .iter()
        .find(|r| r.method == crate::config::Method::Fqi)
    else {
        bail!("{}: the run has no FQI method", path.display());
    };
    let Some(history) = &fqi.fqi_history else {
        bail!(
            "{}: FQI's per-iteration record is missing (runs before the diagnostics existed); \
             rerun the FQI method to diagnose it",
            path.display()
        );
    };
    let rows = rows(history);
    let plot = dir.join("fqi-diagnostics.png");
    // The score the selection compared: validation cost, or the rollouts' mean cost.
    let validated = rows.iter().any(|r| r.validation.is_some());
    let points: Vec<crate::report::CurvePoint> = rows
        .iter()
        .filter(|r| r.score.is_finite())
        .map(|r| crate::report::CurvePoint {
            iteration: r.sampling_iter,
            trajectories: 0,
            mean: r.score,
            stderr: r.validation_stderr.unwrap_or(0.0),
        })
        .collect();
    let chosen = points.iter().position(|p| {
        rows.iter()
            .any(|r| r.chosen && r.sampling_iter == p.iteration)
    });
    let label = if validated {
        "FQI validation cost"
    } else {
        "FQI training rollouts' mean cost"
    };
    crate::report::plot_curves_marked(&[(label.into(), points)], chosen, &plot)?;
    let table = markdown(&rows);
    Ok((rows, table, plot))
}
