//! How well a trained model predicts each (channel, level): per-term prediction errors on
//! held-out transitions, the statistics a servo can weight its terms by (issue 22: FQI's
//! initial theta from the model instead of theta = 1).

use rayon::prelude::*;

use crate::bilinear::{BilinearDynamics, Parallelism};
use crate::error::{invalid, Result};
use crate::features::FeaturePyramid;
use crate::servo::{ChannelTerms, ACTION_DIM};

/// Transitions per parallel task of [`channel_fit`].
const FIT_CHUNK: usize = 64;
use crate::train::TransitionSet;

/// One (channel, level) term's prediction statistics, each the mean over the transitions of
/// a squared norm divided by |y| = H_l W_l (the servo's normalisation).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChannelFit {
    /// |y' - f(y, u)|^2 / |y|: the model's error.
    pub residual: f64,
    /// |y' - y|^2 / |y|: the error of predicting no change.
    pub no_change: f64,
    /// |J u|^2 / |y|: how far the action moves the prediction (the part of the change the
    /// servo can steer).
    pub action: f64,
    /// |y' - f(y, 0)|^2 / |y|: the model's error when it ignores the action taken.
    pub zero_action: f64,
}

impl ChannelFit {
    /// 1 - residual / no_change: the share of the change the model explains (0 for a term
    /// that never changes).
    pub fn explained(&self) -> f64 {
        if self.no_change > 0.0 {
            1.0 - self.residual / self.no_change
        } else {
            0.0
        }
    }
}

/// [`ChannelFit`] of every term (flat index k = l * C + c, the servo's) over the transitions
/// `idx` of `data` (e.g. the model's validation split).
pub fn channel_fit(
    model: &BilinearDynamics,
    data: &TransitionSet,
    idx: &[usize],
) -> Result<Vec<ChannelFit>> {
    model.check()?;
    data.check_model(model)?;
    data.check_indices("channel fit indices", idx)?;
    if idx.is_empty() {
        return Err(invalid("channel fit indices", "empty"));
    }
    let n_cl = model.n_cl();
    let c_n = model.channels;
    // Fixed chunks summed in order: the same result on any number of threads.
    let partial = idx
        .par_chunks(FIT_CHUNK)
        .map(|chunk| -> Result<Vec<ChannelFit>> {
            let mut acc = vec![ChannelFit::default(); n_cl];
            let mut terms = vec![ChannelTerms::default(); n_cl];
            let mut last: Option<(usize, FeaturePyramid)> = None;
            for &i in chunk {
                let tr = &data.transitions[i];
                // Consecutive transitions of a trajectory share a frame: build it once.
                let y = match last.take() {
                    Some((frame, p)) if frame == tr.from => p,
                    _ => data.frames.pyramid(tr.from)?,
                };
                let y1 = data.frames.pyramid(tr.to)?;
                // With the goal y* = y', z = y' - f(y, 0): |z - J u|^2 is the model's error.
                model.servo_terms_with(&y, &y1, &mut terms, Parallelism::Sequential)?;
                let u: [f64; ACTION_DIM] = std::array::from_fn(|j| tr.u[j] as f64);
                for (k, (a, t)) in acc.iter_mut().zip(&terms).enumerate() {
                    let (c, l) = (k % c_n, k / c_n);
                    let (m0, m1) = (y.map(c, l), y1.map(c, l));
                    let nc: f64 = m0
                        .iter()
                        .zip(m1)
                        .map(|(&p, &q)| ((q - p) as f64).powi(2))
                        .sum();
                    a.residual += t.error(&u);
                    a.no_change += nc / m0.len() as f64;
                    a.action += t.action_sq(&u);
                    a.zero_action += t.zz;
                }
                last = Some((tr.to, y1));
            }
            Ok(acc)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut sums = vec![ChannelFit::default(); n_cl];
    for part in partial {
        for (x, y) in sums.iter_mut().zip(part) {
            x.residual += y.residual;
            x.no_change += y.no_change;
            x.action += y.action;
            x.zero_action += y.zero_action;
        }
    }
    let n = idx.len() as f64;
    Ok(sums
        .into_iter()
        .map(|s| ChannelFit {
            // error() of the servo terms can round a hair below 0 on a perfect fit
            residual: (s.residual / n).max(0.0),
            no_change: s.no_change / n,
            action: s.action / n,
            zero_action: s.zero_action / n,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bilinear::Variant;
    use crate::features::{FeatureMaps, FeaturePyramid, Standardizer};
    use crate::train::Transition;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random model and transitions between random frames.
    fn setup(seed: u64) -> (BilinearDynamics, TransitionSet, Vec<usize>) {
        setup_n(seed, 5)
    }

    /// `n` transitions along one trajectory of random frames.
    fn setup_n(seed: u64, n: usize) -> (BilinearDynamics, TransitionSet, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (c, h) = (3, 8);
        let model = BilinearDynamics::glorot(
            c,
            &[(h, h), (h / 2, h / 2)],
            Variant::LocallyConnected,
            3,
            &mut rng,
        )
        .unwrap();
        let frames: Vec<FeaturePyramid> = (0..n + 1)
            .map(|_| {
                let mut m = FeatureMaps::zeros(c, h, h);
                m.data
                    .iter_mut()
                    .for_each(|v| *v = rng.random_range(-1.0..1.0));
                FeaturePyramid::build(&m, &Standardizer::identity(c), 2).unwrap()
            })
            .collect();
        let transitions: Vec<Transition> = (0..n)
            .map(|i| Transition {
                from: i,
                to: i + 1,
                u: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
                trajectory: 0,
            })
            .collect();
        let data = TransitionSet::new(frames, transitions).unwrap();
        (model, data, (0..n).collect())
    }

    #[test]
    fn channel_fit_is_the_mean_per_term_error_of_the_models_predictions() {
        let (model, data, idx) = setup(7);
        let fit = channel_fit(&model, &data, &idx).unwrap();
        assert_eq!(fit.len(), model.n_cl());
        // By hand: predict every transition, compare per (channel, level).
        let mut want = vec![ChannelFit::default(); model.n_cl()];
        for &i in &idx {
            let tr = &data.transitions[i];
            let y = data.frames.pyramid(tr.from).unwrap();
            let y1 = data.frames.pyramid(tr.to).unwrap();
            let pred = model.predict(&y, &tr.u).unwrap();
            let zero = model.predict(&y, &[0.0; 4]).unwrap();
            for l in 0..2 {
                for c in 0..model.channels {
                    let k = l * model.channels + c;
                    let n = y.map(c, l).len() as f64;
                    let sq = |a: &[f32], b: &[f32]| -> f64 {
                        a.iter()
                            .zip(b)
                            .map(|(&p, &q)| ((p - q) as f64).powi(2))
                            .sum::<f64>()
                            / n
                    };
                    want[k].residual += sq(y1.map(c, l), pred.map(c, l)) / idx.len() as f64;
                    want[k].no_change += sq(y1.map(c, l), y.map(c, l)) / idx.len() as f64;
                    want[k].action += sq(pred.map(c, l), zero.map(c, l)) / idx.len() as f64;
                    want[k].zero_action += sq(y1.map(c, l), zero.map(c, l)) / idx.len() as f64;
                }
            }
        }
        for (k, (g, w)) in fit.iter().zip(&want).enumerate() {
            for (name, a, b) in [
                ("residual", g.residual, w.residual),
                ("no_change", g.no_change, w.no_change),
                ("action", g.action, w.action),
                ("zero_action", g.zero_action, w.zero_action),
            ] {
                assert!(
                    (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
                    "term {k} {name}: {a} vs {b}"
                );
            }
            assert!(g.explained() < 1.0);
        }
    }

    #[test]
    fn channel_fit_is_the_same_on_any_number_of_threads() {
        let (model, data, idx) = setup_n(9, 3 * FIT_CHUNK + 5);
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| channel_fit(&model, &data, &idx).unwrap())
        };
        let one = on(1);
        assert_eq!(on(4), one);
        // Out of order, so that no frame is reused: the same statistics up to rounding.
        let mut shuffled = idx.clone();
        shuffled.reverse();
        let back = channel_fit(&model, &data, &shuffled).unwrap();
        for (a, b) in one.iter().zip(&back) {
            assert!((a.residual - b.residual).abs() <= 1e-9 * a.residual.max(1e-9));
            assert!((a.action - b.action).abs() <= 1e-9 * a.action.max(1e-9));
        }
    }

    #[test]
    fn channel_fit_rejects_bad_indices() {
        let (model, data, _) = setup(8);
        assert!(channel_fit(&model, &data, &[]).is_err());
        assert!(channel_fit(&model, &data, &[99]).is_err());
    }
}
