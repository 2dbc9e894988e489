//! Run-directory artifacts (SPEC section 7): results tables in the paper's shape, the
//! learning curve, and image strips of test trajectories.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use vs_protocol::EvalStats;

/// One cell group of the results table: a method evaluated with one feature dynamics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// Feature dynamics, e.g. "pixel, locally connected".
    pub features: String,
    /// Method, e.g. "FQI", "unweighted servo", "zero action".
    pub method: String,
    /// Number of RL training trajectories the method used (the paper's sample counts).
    pub training_trajectories: usize,
    /// Validation trajectories it ran to select its result.
    #[serde(default)]
    pub selection_trajectories: usize,
    pub train_cars: EvalStats,
    pub novel_cars: EvalStats,
}

/// Render the results as two markdown tables shaped like the paper's (rows = feature
/// dynamics, columns = methods): one for the training cars, one for the novel cars.
pub fn results_markdown(rows: &[ResultRow]) -> String {
    let mut features: Vec<&str> = Vec::new();
    let mut methods: Vec<&str> = Vec::new();
    for r in rows {
        if !features.contains(&r.features.as_str()) {
            features.push(&r.features);
        }
        if !methods.contains(&r.method.as_str()) {
            methods.push(&r.method);
        }
    }
    let mut out = String::new();
    for (title, pick) in [
        (
            "Average cost on the cars seen during learning (train cars)",
            0,
        ),
        ("Average cost on novel cars (never seen in training)", 1),
    ] {
        out.push_str(&format!("### {title}\n\n| feature dynamics |"));
        for m in &methods {
            let (n, v) = rows
                .iter()
                .find(|r| r.method == *m)
                .map(|r| (r.training_trajectories, r.selection_trajectories))
                .unwrap_or((0, 0));
            out.push_str(&format!(" {m} ({n} + {v}) |"));
        }
        out.push_str("\n| --- |");
        out.push_str(&" ---: |".repeat(methods.len()));
        out.push('\n');
        for f in &features {
            out.push_str(&format!("| {f} |"));
            for m in &methods {
                match rows.iter().find(|r| r.features == *f && r.method == *m) {
                    Some(r) => {
                        let s = if pick == 0 {
                            &r.train_cars
                        } else {
                            &r.novel_cars
                        };
                        out.push_str(&format!(" {:.2} ± {:.2} |", s.mean, s.stderr));
                    }
                    None => out.push_str(" — |"),
                }
            }
            out.push('\n');
        }
        out.push('\n');
    }
    out.push_str(
        "Cells: mean ± standard error of the undiscounted trajectory cost over the test \
         trajectories (lower is better). The numbers after each method are the \
         trajectories it learned from + the validation trajectories it ran to select its \
         result.\n",
    );
    out
}

/// One point of a learning curve: the validation cost of the theta at one iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Sampling iteration (FQI) or CEM iteration; 0 is the initial theta.
    pub iteration: usize,
    /// RL training trajectories used before this validation.
    pub trajectories: usize,
    pub mean: f64,
    pub stderr: f64,
}

const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

fn register_font() -> bool {
    use std::sync::OnceLock;
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(
                    "sans-serif",
                    plotters::style::FontStyle::Normal,
                    bytes,
                )
                .is_ok()
                {
                    return true;
                }
            }
        }
        false
    })
}

/// Plot validation cost per (sampling) iteration, one line per method, to a PNG.
/// Text needs the DejaVu font (Debian `fonts-dejavu-core`, installed by scripts/setup.sh);
/// without it the curves are drawn without labels.
pub fn plot_learning_curves(curves: &[(String, Vec<CurvePoint>)], path: &Path) -> Result<()> {
    plot_curves_marked(curves, None, path)
}

/// [`plot_learning_curves`], with point `marked` of the first curve circled (the theta the
/// protocol chose).
pub fn plot_curves_marked(
    curves: &[(String, Vec<CurvePoint>)],
    marked: Option<usize>,
    path: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    let (w, h) = (720u32, 480u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let text = register_font();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        let pts = curves.iter().flat_map(|(_, c)| c.iter());
        let xmax = pts.clone().map(|p| p.iteration).max().unwrap_or(1).max(1) as f64;
        let ymax = pts
            .map(|p| p.mean + p.stderr)
            .filter(|v| v.is_finite())
            .fold(1e-3, f64::max)
            * 1.1;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(20);
        if text {
            builder.caption("Validation cost per sampling iteration", ("sans-serif", 20));
            builder.x_label_area_size(40).y_label_area_size(60);
        }
        let mut chart = builder
            .build_cartesian_2d(0.0..xmax * 1.05, 0.0..ymax)
            .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("sampling iteration")
                .y_desc("average validation cost");
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        let palette = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
        for (i, (name, c)) in curves.iter().enumerate() {
            let color = palette[i % palette.len()];
            let series: Vec<(f64, f64)> = c.iter().map(|p| (p.iteration as f64, p.mean)).collect();
            let s = chart
                .draw_series(LineSeries::new(series.clone(), color.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            if text {
                s.label(name.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
            chart
                .draw_series(c.iter().map(|p| {
                    PathElement::new(
                        vec![
                            (p.iteration as f64, p.mean - p.stderr),
                            (p.iteration as f64, p.mean + p.stderr),
                        ],
                        color,
                    )
                }))
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            chart
                .draw_series(
                    series
                        .iter()
                        .map(|&(x, y)| Circle::new((x, y), 4, color.filled())),
                )
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        }
        if let Some(p) = marked.and_then(|i| curves.first().and_then(|(_, c)| c.get(i))) {
            let at = (p.iteration as f64, p.mean);
            chart
                .draw_series(std::iter::once(Circle::new(at, 10, BLACK.stroke_width(3))))
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            if text {
                chart
                    .draw_series(std::iter::once(Text::new(
                        "chosen",
                        (at.0, at.1 * 0.9),
                        ("sans-serif", 16),
                    )))
                    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            }
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        }
        root.present().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Concatenate RGB frames (all `size` x `size`) left to right with a 2-pixel white gap.
/// The caller picks the frames (the paper shows every 10th step and the last).
pub fn image_strip(frames: &[&[u8]], size: u32) -> Result<image::RgbImage> {
    anyhow::ensure!(!frames.is_empty(), "image strip needs at least one frame");
    let gap = 2u32;
    let n = frames.len() as u32;
    let mut out =
        image::RgbImage::from_pixel(n * size + (n - 1) * gap, size, image::Rgb([255, 255, 255]));
    for (i, f) in frames.iter().enumerate() {
        anyhow::ensure!(
            f.len() == (3 * size * size) as usize,
            "frame {i} has {} bytes, expected {}",
            f.len(),
            3 * size * size
        );
        let x0 = i as u32 * (size + gap);
        for v in 0..size {
            for u in 0..size {
                let k = (3 * (v * size + u)) as usize;
                out.put_pixel(x0 + u, v, image::Rgb([f[k], f[k + 1], f[k + 2]]));
            }
        }
    }
    Ok(out)
}

/// Indices of the frames the paper shows of a trajectory of `len` observations:
/// every 10th and the last.
pub fn strip_indices(len: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..len).step_by(10).collect();
    if len > 0 && v.last() != Some(&(len - 1)) {
        v.push(len - 1);
    }
    v
}
