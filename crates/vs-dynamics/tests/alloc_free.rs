//! The servo's per-step path allocates nothing after construction (CONVENTIONS: hot loops
//! allocate nothing). A counting global allocator makes that checkable; it counts per thread
//! so that the test harness's own threads do not interfere. (The pixel model is small enough
//! that `servo_terms` stays on the calling thread.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vs_dynamics::{
    BilinearDynamics, BoxMode, FeatureMaps, FeaturePyramid, ServoPolicy, Standardizer, Theta,
    Variant,
};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn pixel_servo_steps_allocate_nothing() {
    let mut rng = ChaCha8Rng::seed_from_u64(70);
    let sizes = [(32, 32), (16, 16), (8, 8)];
    // Random weights drawn here (not `glorot`, which needs the `train` feature), so that the
    // lean build (`--no-default-features`, no thread pool) runs this test too.
    let mut model = BilinearDynamics::zeros(3, &sizes, Variant::LocallyConnected, 5).unwrap();
    for lvl in &mut model.levels {
        for w in &mut lvl.w {
            *w = rng.random_range(-0.35f32..0.35);
        }
    }
    let std = Standardizer {
        mean: vec![128.0; 3],
        std: vec![64.0; 3],
    };
    let images: Vec<Vec<u8>> = (0..4)
        .map(|_| (0..128 * 128 * 3).map(|_| rng.random::<u8>()).collect())
        .collect();
    let base = FeatureMaps::new(
        3,
        32,
        32,
        (0..3 * 1024)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect(),
    )
    .unwrap();
    let y = FeaturePyramid::from_standardized(base, 3).unwrap();
    // Without and with a spatial window (its weights are computed once, at set_spec), and
    // with the feedforward of the prediction residual (its buffers made at set_spec).
    let windows = [None, vs_dynamics::Window::centered(0.125).ok()];
    let feedforwards = [None, vs_dynamics::Feedforward::from_rate(0.2).unwrap()];
    for (mode, window, feedforward) in [BoxMode::Clip, BoxMode::Exact]
        .into_iter()
        .flat_map(|m| windows.map(|w| (m, w)))
        .flat_map(|(m, w)| feedforwards.map(|f| (m, w, f)))
    {
        let spec = vs_dynamics::ServoSpec {
            mode,
            window,
            feedforward,
        };
        let mut servo = ServoPolicy::new(model.clone(), Theta::ones(9), spec)
            .unwrap()
            .with_standardizer(std.clone())
            .unwrap();
        servo.set_goal_image(&images[0], 128, 128).unwrap();
        let before = allocs();
        let mut acc = 0.0f32;
        for img in &images {
            acc += servo
                .act_from_image(img, 128, 128)
                .unwrap()
                .iter()
                .sum::<f32>();
            acc += servo.act(&y).unwrap().iter().sum::<f32>();
        }
        let after = allocs();
        assert!(acc.is_finite());
        assert_eq!(
            after - before,
            0,
            "{mode:?} {window:?} {feedforward:?}: {} allocations in 8 servo steps",
            after - before
        );
        // The counter does see allocations on this thread.
        let v = std::hint::black_box(String::from("allocates"));
        assert!(allocs() > after && v.len() == 9);
    }
}
