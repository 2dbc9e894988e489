//! Support shared by vs-dynamics' integration tests (each uses a part of it).
#![allow(dead_code)]

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use vs_dynamics::DynamicsDataset;

/// Side of the test frames.
pub const SIZE: usize = 128;

/// A smooth colour pattern seen with offset (ox, oy) pixels.
pub fn render(phase: &[f64; 6], ox: f64, oy: f64) -> Vec<u8> {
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

/// A scene that translates with the action: per trajectory a random pattern phase, then at
/// each step a random action whose u_0, u_1 move the view 4 px (one feature pixel) per unit
/// (u_2, u_3 do nothing): the dynamics a locally connected model can represent.
pub fn translating_dataset(rng: &mut ChaCha8Rng, n_traj: usize, horizon: usize) -> DynamicsDataset {
    let mut images = Vec::with_capacity(n_traj * (horizon + 1) * SIZE * SIZE * 3);
    let mut actions = Vec::new();
    for _ in 0..n_traj {
        let phase: [f64; 6] = std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU));
        let (mut ox, mut oy) = (0.0, 0.0);
        for t in 0..=horizon {
            images.extend(render(&phase, ox, oy));
            if t < horizon {
                let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                ox += 4.0 * u[0] as f64;
                oy += 4.0 * u[1] as f64;
                actions.extend(u);
            }
        }
    }
    frames_dataset(n_traj, horizon, images, actions)
}

/// A data set of 128 x 128 frames without features or metadata: `images` (N, T+1, 128, 128,
/// 3) and `actions` (N, T, 4) of `n_traj` trajectories of `horizon` steps, car model 0.
pub fn frames_dataset(
    n_traj: usize,
    horizon: usize,
    images: Vec<u8>,
    actions: Vec<f32>,
) -> DynamicsDataset {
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
    ds.check().expect("a consistent test data set");
    ds
}
