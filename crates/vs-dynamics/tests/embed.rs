//! What an onboard controller does with this crate alone: train a pixel model on a scene that
//! translates with the action, save it, load the file, and servo back to the goal image.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vs_dynamics::{
    train_from_dataset, BoxMode, DynamicsDataset, ModelFile, ServoPolicy, Theta, TrainParams,
    Variant,
};

const SIZE: usize = 128;

/// A smooth colour pattern seen with offset (ox, oy) pixels.
fn render(phase: &[f64; 6], ox: f64, oy: f64) -> Vec<u8> {
    let tau = std::f64::consts::TAU;
    let mut img = Vec::with_capacity(SIZE * SIZE * 3);
    for y in 0..SIZE {
        for x in 0..SIZE {
            let (xf, yf) = (x as f64 + ox, y as f64 + oy);
            for c in 0..3 {
                let v = 128.0
                    + 55.0 * (tau * xf / (48.0 + 8.0 * c as f64) + phase[c]).sin()
                    + 55.0 * (tau * yf / (40.0 + 12.0 * c as f64) + phase[3 + c]).sin();
                img.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    img
}

#[test]
fn trained_pixel_servo_from_a_model_file_moves_back_to_the_goal() {
    let mut rng = ChaCha8Rng::seed_from_u64(90);
    let (n_traj, horizon) = (6, 15);
    let mut images = Vec::new();
    let mut actions = Vec::new();
    for _ in 0..n_traj {
        let phase: [f64; 6] = std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU));
        let (mut ox, mut oy) = (0.0, 0.0);
        for t in 0..=horizon {
            images.extend(render(&phase, ox, oy));
            if t < horizon {
                // u_0, u_1 move the view 4 px (one feature pixel) per unit; u_2, u_3 do nothing.
                let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                ox += 4.0 * u[0] as f64;
                oy += 4.0 * u[1] as f64;
                actions.extend(u);
            }
        }
    }
    let ds = DynamicsDataset {
        n_traj,
        horizon,
        height: SIZE,
        width: SIZE,
        images,
        actions,
        car_models: vec![0; n_traj],
        features: None,
        metadata: Default::default(),
    };
    let params = TrainParams {
        iterations: 300,
        batch_size: 16,
        learning_rate: 1e-2,
        lr_decay_every: 100,
        quiet: true,
        ..Default::default()
    };
    let (file, report) = train_from_dataset(&ds, &params, Variant::LocallyConnected, 5).unwrap();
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
