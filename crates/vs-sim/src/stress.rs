//! Stress conditions of the task (issue 36): knobs that take the benchmark away from the
//! paper's clean condition, each off by default so that [`crate::task::TaskParams::default`]
//! stays the paper's task bitwise.
//!
//! * `action_delay` (k steps): the action applied at step t is the one computed from the
//!   frame of step t - k (the first k steps apply the zero action). It lives in
//!   [`crate::task::TaskCore::step`], so every consumer of the task sees it; a
//!   `reset_to` empties the queue.
//! * `exposure` (a gain on the rendered RGB: < 1 darker, > 1 brighter) and `image_noise`
//!   (Gaussian noise of this std, in uint8 levels, on every channel of every pixel), applied
//!   in that order to every frame the task renders (observations and goal images, in
//!   [`crate::task::CarFollowing`] and [`crate::vec_env::VecCarFollowing`] alike), rounded
//!   and clipped to 0..=255. The noise of a frame is a function of the episode's seed and
//!   the step only, so an episode's frames are the same every time it is run.
//!
//! * `traffic` (N distractor cars, [`crate::traffic`]): other cars from the target's car set
//!   drive straight along the lanes around the target, drawn in every frame but never in
//!   the target's instance mask, ground truth or cost. Their motion is a function of the
//!   episode's seed only (its own RNG stream: the target's draws are untouched).
//!
//! Two other stress conditions are existing task knobs: `car_speed` (stress values 0, 2.5 as
//! in the authors' code, and 4 m/s) and `desired_offset` (another desired camera height:
//! [`StressParams::desired_offset_at`]).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// The stress knobs, under the task's `stress` key (`[task.stress]` in a run config).
/// `traffic`, the last knob, came after the others: the data's cache key leaves it out at 0
/// (vs-experiment's `task_key`), so stressed configs from before it keep their data.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct StressParams {
    /// Steps between the frame an action was computed from and the step it is applied on
    /// (0: at once, the paper's task).
    pub action_delay: usize,
    /// Std of the Gaussian noise added to the rendered uint8 RGB, in levels (0: none).
    pub image_noise: f32,
    /// Gain on the rendered RGB (1: none; < 1 darker, > 1 brighter).
    pub exposure: f32,
    /// Distractor cars driving around the target (0: none, the paper's task).
    pub traffic: usize,
}

impl Default for StressParams {
    fn default() -> Self {
        Self {
            action_delay: 0,
            image_noise: 0.0,
            exposure: 1.0,
            traffic: 0,
        }
    }
}

/// splitmix64's finalizer.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl StressParams {
    /// The longest action delay, steps.
    pub const MAX_ACTION_DELAY: usize = 50;
    /// The largest image noise std, uint8 levels.
    pub const MAX_IMAGE_NOISE: f32 = 128.0;
    /// The largest exposure gain.
    pub const MAX_EXPOSURE: f32 = 16.0;
    /// The most distractor cars.
    pub const MAX_TRAFFIC: usize = crate::frame::MAX_OTHER_CARS;

    /// Whether these are the paper's task (every knob off).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Whether frames are left as rendered.
    pub fn image_untouched(&self) -> bool {
        self.exposure == 1.0 && self.image_noise == 0.0
    }

    /// The first knob out of its range: (key below the task, value, valid range).
    pub fn check(&self) -> Result<(), (&'static str, String, String)> {
        if self.action_delay > Self::MAX_ACTION_DELAY {
            return Err((
                "stress.action_delay",
                self.action_delay.to_string(),
                format!("0..={} (steps)", Self::MAX_ACTION_DELAY),
            ));
        }
        let n = self.image_noise;
        if !(n.is_finite() && (0.0..=Self::MAX_IMAGE_NOISE).contains(&n)) {
            return Err((
                "stress.image_noise",
                format!("{n:?}"),
                format!("0..={} (std, uint8 levels)", Self::MAX_IMAGE_NOISE),
            ));
        }
        let e = self.exposure;
        if !(e.is_finite() && e > 0.0 && e <= Self::MAX_EXPOSURE) {
            return Err((
                "stress.exposure",
                format!("{e:?}"),
                format!("> 0 and <= {} (gain)", Self::MAX_EXPOSURE),
            ));
        }
        if self.traffic > Self::MAX_TRAFFIC {
            return Err((
                "stress.traffic",
                self.traffic.to_string(),
                format!("0..={} (distractor cars)", Self::MAX_TRAFFIC),
            ));
        }
        Ok(())
    }

    /// A desired quad offset at camera height `h` metres on the paper's line of sight (the
    /// car 2h down the optical axis, pitched pi/6): (-sqrt(3) h, 0, h).
    pub fn desired_offset_at(h: f32) -> [f32; 3] {
        [-3.0_f32.sqrt() * h, 0.0, h]
    }

    /// Apply exposure then noise to `rgb`, the frame of step `t` of the episode of `seed`
    /// (`stream` 0 for observations, 1 for a goal image rendered apart from them).
    /// A no-op when [`Self::image_untouched`].
    pub fn apply_image(&self, rgb: &mut [u8], seed: u64, t: usize, stream: u64) {
        if self.image_untouched() {
            return;
        }
        let gain = self.exposure;
        if self.image_noise > 0.0 {
            let key = mix(seed ^ mix((t as u64) << 1 | (stream & 1)));
            let mut rng = ChaCha8Rng::seed_from_u64(key);
            let normal = Normal::new(0.0f32, self.image_noise).expect("checked std");
            for v in rgb.iter_mut() {
                let x = f32::from(*v) * gain + normal.sample(&mut rng);
                *v = x.round().clamp(0.0, 255.0) as u8;
            }
        } else {
            for v in rgb.iter_mut() {
                *v = (f32::from(*v) * gain).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_touch_nothing_and_knobs_are_checked_by_key() {
        let p = StressParams::default();
        assert!(p.is_default() && p.image_untouched() && p.check().is_ok());
        let mut rgb: Vec<u8> = (0..=255).collect();
        let before = rgb.clone();
        p.apply_image(&mut rgb, 3, 4, 0);
        assert_eq!(rgb, before);
        let bad = |s: StressParams| s.check().unwrap_err().0;
        let d = StressParams::default;
        assert_eq!(
            bad(StressParams {
                action_delay: 51,
                ..d()
            }),
            "stress.action_delay"
        );
        assert_eq!(
            bad(StressParams {
                image_noise: -1.0,
                ..d()
            }),
            "stress.image_noise"
        );
        assert_eq!(
            bad(StressParams {
                image_noise: f32::NAN,
                ..d()
            }),
            "stress.image_noise"
        );
        assert_eq!(
            bad(StressParams {
                exposure: 0.0,
                ..d()
            }),
            "stress.exposure"
        );
        assert_eq!(
            bad(StressParams {
                exposure: f32::INFINITY,
                ..d()
            }),
            "stress.exposure"
        );
        let e = StressParams { traffic: 13, ..d() }.check().unwrap_err();
        assert_eq!((e.0, e.1.as_str()), ("stress.traffic", "13"));
        assert!(e.2.contains("0..=12"), "{}", e.2);
        assert!(StressParams { traffic: 12, ..d() }.check().is_ok());
    }

    #[test]
    fn traffic_is_the_last_knob_written() {
        // vs-experiment's data key strips `,"traffic":0` from the end of a stressed task's
        // JSON to hash what configs from before the knob wrote: it must come last.
        let noisy = StressParams {
            image_noise: 8.0,
            ..StressParams::default()
        };
        assert_eq!(
            serde_json::to_string(&noisy).unwrap(),
            r#"{"action_delay":0,"image_noise":8.0,"exposure":1.0,"traffic":0}"#
        );
        let busy = StressParams {
            traffic: 8,
            ..noisy.clone()
        };
        let json = serde_json::to_string(&busy).unwrap();
        assert!(json.ends_with(r#","traffic":8}"#), "{json}");
        assert_eq!(serde_json::from_str::<StressParams>(&json).unwrap(), busy);
        // Configs from before the knob read as traffic 0.
        let before = r#"{"action_delay":0,"image_noise":8.0,"exposure":1.0}"#;
        assert_eq!(serde_json::from_str::<StressParams>(before).unwrap(), noisy);
    }

    #[test]
    fn exposure_scales_and_noise_is_seeded() {
        // Darker, then brighter (saturating at 255).
        for (exposure, want) in [(0.5, [0u8, 5, 50, 128]), (2.0, [0, 20, 200, 255])] {
            let stress = StressParams {
                exposure,
                ..StressParams::default()
            };
            let mut rgb = vec![0u8, 10, 100, 255];
            stress.apply_image(&mut rgb, 0, 0, 0);
            assert_eq!(rgb, want, "exposure {exposure}");
        }
        let noisy = StressParams {
            image_noise: 8.0,
            ..StressParams::default()
        };
        let frame = vec![128u8; 3 * 64 * 64];
        let run = |seed, t, stream| {
            let mut f = frame.clone();
            noisy.apply_image(&mut f, seed, t, stream);
            f
        };
        let a = run(7, 3, 0);
        assert_eq!(a, run(7, 3, 0), "same episode and step, same noise");
        assert_ne!(a, run(7, 4, 0));
        assert_ne!(a, run(8, 3, 0));
        assert_ne!(a, run(7, 3, 1));
        let n = a.len() as f64;
        let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = a
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!((mean - 128.0).abs() < 0.3, "mean {mean}");
        assert!((var.sqrt() - 8.0).abs() < 0.3, "std {}", var.sqrt());
    }
}
