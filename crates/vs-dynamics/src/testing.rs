//! Fixtures shared by the unit tests: random feature pyramids and random models.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::bilinear::{BilinearDynamics, Variant};
use crate::features::{FeatureMaps, FeaturePyramid};

/// A pyramid of `c` channels at `sizes` with values uniform in [-half, half).
pub(crate) fn random_pyramid(
    rng: &mut ChaCha8Rng,
    c: usize,
    sizes: &[(usize, usize)],
    half: f32,
) -> FeaturePyramid {
    let levels = sizes
        .iter()
        .map(|&(h, w)| {
            FeatureMaps::new(
                c,
                h,
                w,
                (0..c * h * w)
                    .map(|_| rng.random_range(-half..half))
                    .collect(),
            )
            .unwrap()
        })
        .collect();
    FeaturePyramid::from_levels(levels).unwrap()
}

/// A model of `c` channels at `sizes`: Glorot weights, then biases uniform in [-half, half).
pub(crate) fn random_model(
    rng: &mut ChaCha8Rng,
    c: usize,
    sizes: &[(usize, usize)],
    v: Variant,
    nf: usize,
    half: f32,
) -> BilinearDynamics {
    let mut m = BilinearDynamics::glorot(c, sizes, v, nf, rng).unwrap();
    for l in &mut m.levels {
        for b in &mut l.b {
            *b = rng.random_range(-half..half);
        }
    }
    m
}
