use rand::{Rng, SeedableRng};
use std::time::Instant;
use vs_dynamics::*;
fn main() {
    let c: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let sizes = [(32, 32), (16, 16), (8, 8)];
    let m = BilinearDynamics::glorot(c, &sizes, Variant::LocallyConnected, 5, &mut rng).unwrap();
    let base = FeatureMaps::new(c, 32, 32, (0..c * 1024).map(|_| rng.random_range(-1.0f32..1.0)).collect()).unwrap();
    let y = FeaturePyramid::from_standardized(base, 3).unwrap();
    let mut out = vec![ChannelTerms::default(); m.n_cl()];
    let reps = (2000 / c).max(3);
    let mut best = f64::MAX;
    for _ in 0..reps {
        let t = Instant::now();
        m.servo_terms_with(&y, &y, &mut out, Parallelism::Sequential).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
    }
    let bytes = m.param_bytes() as f64;
    let fma = (c * 1344 * 125) as f64;
    println!("C={c}: best {:.3} ms, {:.2} GB/s, {:.2} GFMA/s", best * 1e3, bytes / best / 1e9, fma / best / 1e9);
}
