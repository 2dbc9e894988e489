//! The dynamics data set: the first surviving seeds in seed order, whatever the number of
//! tasks run side by side, with the frames of discarded episodes' slots reused.

use vs_experiment::datagen::{generate, DataParams};
use vs_protocol::Progress;
use vs_sim::task::TaskParams;

#[test]
fn data_sets_are_the_same_whatever_the_parallel_tasks_and_discards() {
    let task = TaskParams::default();
    let mut params = DataParams {
        trajectories: 6,
        steps: 12,
        parallel: 1,
        ..DataParams::default()
    };
    // A data policy that often loses the car: episodes are discarded and their slots go to
    // later seeds, so the slots must be put back in seed order.
    params.policy.noise_std = 1.0;
    params.policy.tightness = 0.01;
    params.policy.avoid_occlusion = false;
    let one = generate(&task, &params, Progress::Hidden).unwrap();
    let discarded: usize = one.metadata["discarded_episodes"].parse().unwrap();
    assert!(
        discarded > 0,
        "no episode was discarded: the test checks nothing"
    );
    let frame = 128 * 128 * 3;
    assert_eq!(one.images.len(), 6 * 13 * frame);
    for k in 0..6 {
        assert!(
            one.image(k, 12).iter().any(|&b| b != 0),
            "trajectory {k}: its last frame was never written"
        );
    }
    for parallel in [3, 4] {
        params.parallel = parallel;
        let many = generate(&task, &params, Progress::Hidden).unwrap();
        assert_eq!(many.metadata, one.metadata, "parallel {parallel}");
        assert_eq!(many.car_models, one.car_models, "parallel {parallel}");
        assert_eq!(many.actions, one.actions, "parallel {parallel}");
        assert!(
            many.images == one.images,
            "parallel {parallel}: images differ"
        );
    }
}
