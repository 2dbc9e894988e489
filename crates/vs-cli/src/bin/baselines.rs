//! `baselines`: the paper's baselines beside the learned servo.
//!
//! `baselines classical --out DIR` runs the classical IBVS/PBVS baselines on ground truth:
//! gain selection on the 10 validation trajectories for every variant, then the test
//! trajectories with train and novel cars; writes DIR/results.json and DIR/results.md and
//! prints the table.
//!
//! A flag out of range gives one line naming it and its valid range, exit status 2, before
//! DIR is created; failures during the work exit with status 1.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use vs_baselines::{
    classical_markdown, parse_gains, run_classical, ClassicalConfig, InteractionAt, Variant,
};
use vs_cli::{float_in, int_in, parse_args};
use vs_experiment::validate::{limits, validate_task};
use vs_protocol::Progress;

#[derive(Parser, Debug)]
#[command(
    name = "baselines",
    version,
    about = "The paper's baselines in the vservo simulator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// IBVS and PBVS with ground-truth sources: gain selection, then test evaluation.
    Classical(ClassicalArgs),
}

#[derive(Args, Debug)]
struct ClassicalArgs {
    /// Output directory (created): results.json and results.md.
    #[arg(long)]
    out: PathBuf,
    /// Test trajectories per car set (1..=100).
    #[arg(long, default_value_t = 100, value_parser = int_in(limits::N_TEST))]
    n_test: usize,
    /// Tasks stepped and rendered together.
    #[arg(long, default_value_t = 32, value_parser = int_in(limits::PARALLEL))]
    parallel: usize,
    /// Gains tried on the validation trajectories: lo:hi:step or a comma-separated list.
    #[arg(long, default_value = "0.05:2.0:0.05", value_parser = checked_gains)]
    gains: String,
    /// Variants, comma-separated (default: all): zero, ibvs-bbox, ibvs-next-bbox,
    /// pbvs-pose, pbvs-pose-no-rotation, pbvs-next-pose, pbvs-next-pose-no-rotation.
    #[arg(long, value_delimiter = ',')]
    variants: Option<Vec<Variant>>,
    /// Where IBVS evaluates its interaction matrix: current, desired or mean.
    #[arg(long, default_value = "mean")]
    interaction: InteractionAt,
    /// Car speed, m/s (paper 1.0; the authors' code 2.5; 0..=30).
    #[arg(long, value_parser = float_in(limits::CAR_SPEED), allow_negative_numbers = true)]
    car_speed: Option<f32>,
    /// No progress bars.
    #[arg(long)]
    quiet: bool,
}

/// `--gains` as given, once it parses (so a bad list is a usage error).
fn checked_gains(s: &str) -> Result<String, String> {
    parse_gains(s)
        .map(|_| s.to_string())
        .map_err(|e| e.to_string())
}

fn classical(args: ClassicalArgs) -> Result<()> {
    let mut cfg = ClassicalConfig {
        gains: parse_gains(&args.gains).context("--gains")?,
        n_test: args.n_test,
        parallel: args.parallel,
        interaction: args.interaction,
        ..ClassicalConfig::default()
    };
    if let Some(v) = args.variants {
        cfg.variants = v;
    }
    if let Some(s) = args.car_speed {
        cfg.task.car_speed = s;
    }
    if let Err(e) = validate_task(&cfg.task) {
        eprintln!("error: invalid config value {e}");
        std::process::exit(2);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let progress = if args.quiet {
        Progress::Hidden
    } else {
        Progress::Bar
    };
    let results = run_classical(&cfg, progress).context("classical baselines")?;
    let json = args.out.join("results.json");
    std::fs::write(&json, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = classical_markdown(&results);
    let md_path = args.out.join("results.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    println!("{md}");
    println!("wrote {} and {}", json.display(), md_path.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli: Cli = parse_args();
    let r = match cli.command {
        Command::Classical(args) => classical(args),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
