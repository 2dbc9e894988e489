//! The servo of an onboard controller in its leanest form: it builds with
//! `cargo build -p vs-dynamics --no-default-features --example lean_servo` (no training, no
//! progress bars, no thread pool) as well as with the defaults.
//!
//! `lean_servo MODEL THETA FEATURES`: FEATURES holds raw float32 feature maps (little-endian,
//! frames of C x 32 x 32, the model's channels); the first frame is the goal, every following
//! frame is a current view. Prints one action per current frame, `[vx, vy, vz, wz]` in `{:?}`
//! form (exact: Rust prints the shortest text that reads back as the same f32).

use std::process::ExitCode;

use vs_dynamics::{
    BoxMode, FeatureMaps, FeaturePyramid, ModelFile, ServoPolicy, Standardizer, Theta,
};

const SIZE: usize = 32;

fn run(args: &[String]) -> Result<(), String> {
    let [model, theta, features] = args else {
        return Err("usage: lean_servo MODEL THETA FEATURES".into());
    };
    let file = ModelFile::load(model).map_err(|e| e.to_string())?;
    let theta = Theta::load(theta).map_err(|e| e.to_string())?;
    let channels = file.dynamics.channels;
    let levels = file.dynamics.n_levels();
    let standardizer = file
        .standardizer
        .clone()
        .unwrap_or_else(|| Standardizer::identity(channels));
    let mut servo =
        ServoPolicy::from_model_file(&file, theta, BoxMode::Clip).map_err(|e| e.to_string())?;
    let bytes = std::fs::read(features).map_err(|e| format!("{features}: {e}"))?;
    let frame = channels * SIZE * SIZE;
    if bytes.len() % (4 * frame) != 0 || bytes.len() < 8 * frame {
        return Err(format!(
            "{features}: {} bytes is not a goal frame plus at least one frame of {channels} x {SIZE} x {SIZE} float32",
            bytes.len()
        ));
    }
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let pyramid = |i: usize| {
        let maps = FeatureMaps::new(
            channels,
            SIZE,
            SIZE,
            values[i * frame..(i + 1) * frame].to_vec(),
        )?;
        FeaturePyramid::build(&maps, &standardizer, levels)
    };
    let goal = pyramid(0).map_err(|e| e.to_string())?;
    servo.set_goal(&goal).map_err(|e| e.to_string())?;
    for i in 1..values.len() / frame {
        let y = pyramid(i).map_err(|e| e.to_string())?;
        let u = servo.act(&y).map_err(|e| e.to_string())?;
        println!("{u:?}");
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
