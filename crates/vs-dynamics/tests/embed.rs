//! What an onboard controller does with this crate alone: train a pixel model on a scene that
//! translates with the action, save it, load the file, and servo back to the goal image.

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use vs_dynamics::{
    train_from_dataset, BoxMode, ModelFile, ServoPolicy, Theta, TrainParams, TrainReport, Variant,
};

use common::{render, translating_dataset, SIZE};

/// A pixel model trained on the translating scene of `seed` (6 trajectories of 15 steps),
/// `val_fraction` of the trajectories held out.
fn train_translating(seed: u64, val_fraction: f64) -> (ModelFile, TrainReport) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ds = translating_dataset(&mut rng, 6, 15);
    let params = TrainParams {
        iterations: 300,
        batch_size: 16,
        learning_rate: 1e-2,
        lr_decay_every: 100,
        val_fraction,
        quiet: true,
        ..TrainParams::default()
    };
    train_from_dataset(&ds, &params, Variant::LocallyConnected, 5).unwrap()
}

#[test]
fn trained_pixel_servo_from_a_model_file_moves_back_to_the_goal() {
    let (file, report) = train_translating(90, TrainParams::default().val_fraction);
    assert!(report.val_loss.unwrap() < report.val_baseline_loss.unwrap());

    let dir = std::env::temp_dir().join(format!("vs-dynamics-embed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pixels.safetensors");
    file.save(&path).unwrap();
    let loaded = ModelFile::load(&path).unwrap();
    assert_eq!(loaded, file);

    let mut servo =
        ServoPolicy::from_model_file(&loaded, Theta::ones(loaded.dynamics.n_cl()), BoxMode::Clip)
            .unwrap();
    let phase = [0.3, 1.7, 4.0, 2.2, 5.1, 0.9];
    servo
        .set_goal_image(&render(&phase, 0.0, 0.0), SIZE, SIZE)
        .unwrap();
    // The view drifted +6 px in x: undoing it needs u_0 < 0, and nothing much in y.
    let u = servo
        .act_from_image(&render(&phase, 6.0, 0.0), SIZE, SIZE)
        .unwrap();
    eprintln!("x drift +6 px: u = {u:?}");
    assert!(u[0] < -0.3 && u[1].abs() < u[0].abs(), "x drift: {u:?}");
    let u = servo
        .act_from_image(&render(&phase, 0.0, -6.0), SIZE, SIZE)
        .unwrap();
    assert!(u[1] > 0.3 && u[0].abs() < u[1].abs(), "y drift: {u:?}");
    // At the goal, the servo stays (nearly) still.
    let u = servo
        .act_from_image(&render(&phase, 0.0, 0.0), SIZE, SIZE)
        .unwrap();
    assert!(u[0].abs() < 0.3 && u[1].abs() < 0.3, "at goal: {u:?}");
}

#[test]
fn pixel_model_learns_translating_images() {
    let (file, report) = train_translating(23, 0.34);
    assert_eq!(file.feature_kind, "pixels");
    assert_eq!(
        file.dynamics.level_sizes(),
        vec![(32, 32), (16, 16), (8, 8)]
    );
    let (val, base) = (report.val_loss.unwrap(), report.val_baseline_loss.unwrap());
    eprintln!(
        "translating images: val {val:.4}, no-change baseline {base:.4}, train {:.4}",
        report.final_train_loss
    );
    assert!(
        val < 0.5 * base,
        "validation loss {val} not clearly below the no-change baseline {base}"
    );
    // The standardizer was fitted on training trajectories: means near the pattern's 128.
    let s = file.standardizer.as_ref().unwrap();
    assert!(
        s.mean.iter().all(|&m| (m - 128.0).abs() < 20.0),
        "{:?}",
        s.mean
    );
}
