//! The determinism promise for training (issue 11): the same data and seed give bitwise
//! identical weights, standardizer and losses whatever the number of rayon threads. Training
//! runs inside rayon pools of 1, 2 and 3 threads (a pool's `install` also governs every
//! `par_iter` inside it).

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vs_dynamics::train::{train, TrainReport};
use vs_dynamics::{
    train_from_dataset, BilinearDynamics, DynamicsDataset, FeatureMaps, FeaturePyramid, ModelFile,
    TrainParams, TransitionSet, Variant,
};

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool")
        .install(f)
}

/// Random 128x128 images with random actions: what matters is that the arithmetic is the same.
fn dataset() -> DynamicsDataset {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (n, t) = (5, 6);
    let images = (0..n * (t + 1) * 128 * 128 * 3)
        .map(|_| rng.random())
        .collect();
    let actions = (0..n * t * 4)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    common::frames_dataset(n, t, images, actions)
}

fn params() -> TrainParams {
    TrainParams {
        iterations: 120,
        batch_size: 8,
        val_fraction: 0.2,
        seed: 4,
        quiet: true,
        ..TrainParams::default()
    }
}

fn model_bits(m: &BilinearDynamics) -> Vec<u32> {
    m.levels
        .iter()
        .flat_map(|l| l.w.iter().chain(&l.b))
        .map(|x| x.to_bits())
        .collect()
}

fn report_bits(r: &TrainReport) -> Vec<u64> {
    let mut v = vec![r.final_train_loss.to_bits()];
    v.extend(r.val_loss.map(f64::to_bits));
    v.extend(r.val_baseline_loss.map(f64::to_bits));
    v.extend(r.history.iter().map(|&(i, l)| i as u64 ^ l.to_bits()));
    v
}

fn file_bits(m: &ModelFile) -> (Vec<u32>, Vec<u32>) {
    let s = m.standardizer.as_ref().expect("a standardizer");
    (
        model_bits(&m.dynamics),
        s.mean.iter().chain(&s.std).map(|x| x.to_bits()).collect(),
    )
}

#[test]
fn pixel_training_is_bitwise_identical_for_any_thread_count() {
    let ds = dataset();
    let run = |threads| {
        in_pool(threads, || {
            assert_eq!(rayon::current_num_threads(), threads);
            train_from_dataset(&ds, &params(), Variant::LocallyConnected, 5).unwrap()
        })
    };
    let (m1, r1) = run(1);
    // the run did train: the weights moved away from the Glorot draw of the same seed
    assert!(r1.history.len() >= 2);
    assert_ne!(r1.history[0].1, r1.history.last().unwrap().1);
    // (the comparison can tell runs apart: another seed gives other weights)
    let other = TrainParams {
        seed: 5,
        ..params()
    };
    let (m5, _) = in_pool(2, || {
        train_from_dataset(&ds, &other, Variant::LocallyConnected, 5)
    })
    .unwrap();
    assert_ne!(file_bits(&m5).0, file_bits(&m1).0);
    for threads in [2, 3] {
        let (m, r) = run(threads);
        assert_eq!(
            file_bits(&m),
            file_bits(&m1),
            "weights or standardizer differ with {threads} threads"
        );
        assert_eq!(
            report_bits(&r),
            report_bits(&r1),
            "losses differ with {threads} threads"
        );
    }
}

/// The fully connected variant trains through faer matrix products: the same promise.
#[test]
fn fully_connected_training_is_bitwise_identical_for_any_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let sizes = [(8, 8), (4, 4)];
    let trajectories: Vec<(Vec<FeaturePyramid>, Vec<[f32; 4]>)> = (0..4)
        .map(|_| {
            let frames = (0..6)
                .map(|_| {
                    let base = FeatureMaps::new(
                        2,
                        8,
                        8,
                        (0..128).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                    )
                    .unwrap();
                    FeaturePyramid::from_standardized(base, 2).unwrap()
                })
                .collect();
            let actions = (0..5)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
                .collect();
            (frames, actions)
        })
        .collect();
    let data = TransitionSet::from_trajectories(trajectories).unwrap();
    let split = data.split_by_trajectory(0.25, 1).unwrap();
    let run = |threads| {
        in_pool(threads, || {
            let mut init = ChaCha8Rng::seed_from_u64(23);
            let mut m =
                BilinearDynamics::glorot(2, &sizes, Variant::FullyConnected, 0, &mut init).unwrap();
            let r = train(&mut m, &data, &split, &params()).unwrap();
            (m, r)
        })
    };
    let (m1, r1) = run(1);
    for threads in [2, 3] {
        let (m, r) = run(threads);
        assert_eq!(model_bits(&m), model_bits(&m1), "{threads} threads");
        assert_eq!(report_bits(&r), report_bits(&r1), "{threads} threads");
    }
}
