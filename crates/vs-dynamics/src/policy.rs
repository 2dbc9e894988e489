//! The servo as a task object (SPEC section 4), in the spirit of ViSP's vpServo: a model, the
//! weights theta, a goal, and `act` computing the control law.
//!
//! u = argmin_u sum_{c,l} w_cl / |y_cl| |y*_cl - f_cl(y_cl, u)|^2 + sum_j lambda_j u_j^2,
//! solved in closed form from [`BilinearDynamics::servo_terms`] and [`NormalEquations`](crate::servo::NormalEquations),
//! then clipped to [-1, 1]^4 (or solved exactly over the box). After construction, every
//! step reuses preallocated buffers: `act` and `act_from_image` allocate nothing.

use std::sync::Arc;

use crate::bilinear::Parallelism;
use crate::bilinear::{BilinearDynamics, TermMaps};
use crate::error::{invalid, Result};
use crate::features::{
    pixel_features_into, FeatureMaps, FeaturePyramid, Standardizer, FEATURE_SIZE,
};
use crate::model::ModelFile;
use crate::servo::{servo_action, BoxMode, ChannelTerms, Feedforward, Window, WindowWeights};
use crate::spec::ServoSpec;

pub use crate::servo::Theta;

/// A visual servo: bilinear model + theta + goal features.
#[derive(Clone, Debug)]
pub struct ServoPolicy {
    model: Arc<BilinearDynamics>,
    theta: Theta,
    mode: BoxMode,
    /// The spatial window on the feature errors and its per-level weights (None: the paper's
    /// servo, every position weighs 1).
    window: Option<(Window, WindowWeights)>,
    /// The feedforward of the prediction residual and its state within the episode (None:
    /// the paper's servo).
    feedforward: Option<FeedforwardState>,
    standardizer: Option<Standardizer>,
    goal: Option<FeaturePyramid>,
    terms: Vec<ChannelTerms>,
    /// Scratch for image input: raw pixel features and their pyramid.
    raw: FeatureMaps,
    current: FeaturePyramid,
    identity: Standardizer,
}

/// What the feedforward ([`Feedforward`]) carries from one step to the next, in buffers
/// made once.
#[derive(Clone, Debug)]
struct FeedforwardState {
    ff: Feedforward,
    /// The latest observation y_t (what the applied action acts on).
    last_y: FeaturePyramid,
    /// The model's term maps at y_t, kept by the servo's terms: f(y_t, u) for any u.
    maps: TermMaps,
    /// f(y_t, u_t): the prediction the next observation is compared with.
    pred: FeaturePyramid,
    /// The exponential mean R of the residuals.
    mean: FeaturePyramid,
    /// The goal the servo servos on, y* - gain R.
    goal: FeaturePyramid,
    /// `last_y` holds an observation that no action has been applied to yet.
    observed: bool,
    /// `pred` holds the prediction for the next observation.
    predicted: bool,
    /// `mean` holds at least one residual of this episode.
    started: bool,
}

impl FeedforwardState {
    fn new(ff: Feedforward, model: &BilinearDynamics) -> Result<Self> {
        let (sizes, channels) = (model.level_sizes(), model.channels);
        let zeros = || {
            FeaturePyramid::from_levels(
                sizes
                    .iter()
                    .map(|&(h, w)| FeatureMaps::zeros(channels, h, w))
                    .collect(),
            )
        };
        Ok(Self {
            ff,
            last_y: zeros()?,
            maps: model.term_maps_buffer(),
            pred: zeros()?,
            mean: zeros()?,
            goal: zeros()?,
            observed: false,
            predicted: false,
            started: false,
        })
    }

    /// A new episode: no residual yet.
    fn clear(&mut self) {
        self.observed = false;
        self.predicted = false;
        self.started = false;
    }

    /// Take observation `y` (against goal `y_star`): update the residuals' mean with
    /// y - f(y_prev, u_prev) when a prediction is pending, and the goal the servo servos on.
    fn observe(&mut self, y: &FeaturePyramid, y_star: &FeaturePyramid) {
        let a = self.ff.rate as f32;
        if self.predicted {
            for ((m, yl), pl) in self
                .mean
                .levels
                .iter_mut()
                .zip(&y.levels)
                .zip(&self.pred.levels)
            {
                for ((m, &yv), &pv) in m.data.iter_mut().zip(&yl.data).zip(&pl.data) {
                    let r = yv - pv;
                    *m = if self.started { *m + a * (r - *m) } else { r };
                }
            }
            self.started = true;
        }
        self.predicted = false;
        let gain = self.ff.gain as f32;
        for (((g, gs), m), (ly, yl)) in self
            .goal
            .levels
            .iter_mut()
            .zip(&y_star.levels)
            .zip(&self.mean.levels)
            .zip(self.last_y.levels.iter_mut().zip(&y.levels))
        {
            ly.data.copy_from_slice(&yl.data);
            if self.started {
                for ((g, &s), &m) in g.data.iter_mut().zip(&gs.data).zip(&m.data) {
                    *g = s - gain * m;
                }
            } else {
                g.data.copy_from_slice(&gs.data);
            }
        }
        self.observed = true;
    }
}

impl ServoPolicy {
    /// A servo for `model` with weights `theta` (validated: one finite w >= 0 per
    /// (channel, level), k = l * C + c, and finite lambda >= 0) acting as `spec` says
    /// ([`ServoSpec`], validated; a bare [`BoxMode`] is the paper's servo in that mode).
    pub fn new(
        model: impl Into<Arc<BilinearDynamics>>,
        theta: Theta,
        spec: impl Into<ServoSpec>,
    ) -> Result<Self> {
        let spec = spec.into();
        let model = model.into();
        model.check()?;
        theta.validate(model.n_cl())?;
        let levels = model
            .level_sizes()
            .iter()
            .map(|&(h, w)| FeatureMaps::zeros(model.channels, h, w))
            .collect();
        let current = FeaturePyramid::from_levels(levels)?;
        let terms = vec![ChannelTerms::default(); model.n_cl()];
        let mut servo = Self {
            theta,
            mode: spec.mode,
            window: None,
            feedforward: None,
            standardizer: None,
            goal: None,
            terms,
            raw: FeatureMaps::zeros(3, FEATURE_SIZE, FEATURE_SIZE),
            current,
            identity: Standardizer::identity(model.channels),
            model,
        };
        servo.set_spec(spec)?;
        Ok(servo)
    }

    /// A servo from a loaded model file, acting as `spec` says; the file's standardizer (if
    /// any) is used by the image methods.
    pub fn from_model_file(
        file: &ModelFile,
        theta: Theta,
        spec: impl Into<ServoSpec>,
    ) -> Result<Self> {
        file.check()?;
        let mut s = Self::new(file.dynamics.clone(), theta, spec)?;
        s.standardizer = file.standardizer.clone();
        Ok(s)
    }

    /// The servo a run directory serves ([`crate::ServoBundle`], `DIR/servo.json`): its
    /// model file, and the theta and box mode of `method` (None: the method the bundle
    /// serves: the action-weight search, else FQI, when run). The model's feature spec is checked against the bundle's.
    pub fn load(dir: impl AsRef<std::path::Path>, method: Option<&str>) -> Result<Self> {
        Self::from_bundle(&crate::bundle::BundleServo::open(dir, method)?)
    }

    /// The servo of a loaded bundle: its model file, theta and spec.
    pub fn from_bundle(s: &crate::bundle::BundleServo) -> Result<Self> {
        Self::from_model_file(&s.model, s.theta.clone(), s.servo)
    }

    /// Act as `spec` says from now on (validated first: a refused spec leaves the servo as
    /// it was). A window's weights and a feedforward's buffers are made here; a feedforward's
    /// state starts empty.
    pub fn set_spec(&mut self, spec: ServoSpec) -> Result<()> {
        spec.validate()
            .map_err(|e| invalid("servo spec", e.to_string()))?;
        self.set_window(spec.window)?;
        self.set_feedforward(spec.feedforward)?;
        self.mode = spec.mode;
        Ok(())
    }

    /// How this servo acts besides its model and theta.
    pub fn spec(&self) -> ServoSpec {
        ServoSpec {
            mode: self.mode,
            window: self.window.as_ref().map(|(w, _)| *w),
            feedforward: self.feedforward.as_ref().map(|s| s.ff),
        }
    }

    /// Feed the prediction residual forward ([`Feedforward`], validated; None: the paper's
    /// servo). Its buffers are made here; the state starts empty and a new goal clears it.
    /// With it the servo must learn which action was applied after every observation:
    /// [`ServoPolicy::act`] assumes its own, [`ServoPolicy::observe`] callers call
    /// [`ServoPolicy::applied`].
    fn set_feedforward(&mut self, feedforward: Option<Feedforward>) -> Result<()> {
        self.feedforward = match feedforward {
            Some(f) => {
                f.validate()
                    .map_err(|e| invalid("servo feedforward", e.to_string()))?;
                Some(FeedforwardState::new(f, &self.model)?)
            }
            None => None,
        };
        Ok(())
    }

    /// The action `u` (normalized) was applied after the last observation: with a
    /// feedforward, predict f(y, u), which the next observation's residual is taken against
    /// (without one, nothing to do). Allocates nothing.
    pub fn applied(&mut self, u: &[f64; 4]) -> Result<()> {
        if let Some(st) = &mut self.feedforward {
            if !st.observed {
                return Err(invalid(
                    "servo feedforward",
                    "an action applied with no observation before it: call observe first",
                ));
            }
            self.model
                .predict_from_maps(&st.last_y, &st.maps, u, &mut st.pred)?;
            st.observed = false;
            st.predicted = true;
        }
        Ok(())
    }

    /// Weigh the feature errors by a spatial window ([`Window`], validated; None: the
    /// paper's servo). Its weights are computed once here, for the model's level sizes.
    fn set_window(&mut self, window: Option<Window>) -> Result<()> {
        self.window = match window {
            Some(w) => {
                w.validate()
                    .map_err(|e| invalid("servo window", e.to_string()))?;
                Some((w, w.pyramid_weights(&self.model.level_sizes())))
            }
            None => None,
        };
        Ok(())
    }

    /// Use `s` to standardize raw features in the image methods.
    pub fn with_standardizer(mut self, s: Standardizer) -> Result<Self> {
        s.check_for(self.model.channels, "standardizer channels")?;
        self.standardizer = Some(s);
        Ok(self)
    }

    /// The dynamics model.
    pub fn model(&self) -> &BilinearDynamics {
        &self.model
    }

    /// Current theta.
    pub fn theta(&self) -> &Theta {
        &self.theta
    }

    /// Replace theta (validated).
    pub fn set_theta(&mut self, theta: Theta) -> Result<()> {
        theta.validate(self.model.n_cl())?;
        self.theta = theta;
        Ok(())
    }

    /// Box handling of the action.
    pub fn mode(&self) -> BoxMode {
        self.mode
    }

    /// The goal features y* (standardized pyramid of the first frame).
    pub fn set_goal(&mut self, y_star: &FeaturePyramid) -> Result<()> {
        self.model.expect_input("servo goal y*", y_star)?;
        if y_star
            .levels
            .iter()
            .any(|m| m.data.iter().any(|v| !v.is_finite()))
        {
            return Err(invalid("servo goal y*", "holds non-finite values"));
        }
        match &mut self.goal {
            Some(g) => g.clone_from(y_star),
            None => self.goal = Some(y_star.clone()),
        }
        if let Some(st) = &mut self.feedforward {
            st.clear();
        }
        Ok(())
    }

    /// The goal from an RGB image (pixel models only).
    pub fn set_goal_image(&mut self, rgb: &[u8], width: usize, height: usize) -> Result<()> {
        self.pixel_pyramid(rgb, width, height)?;
        let cur = std::mem::replace(&mut self.current, FeaturePyramid { levels: Vec::new() });
        let r = self.set_goal(&cur);
        self.current = cur;
        r
    }

    /// Change how the action meets the box [-1, 1]^4.
    pub fn set_mode(&mut self, mode: BoxMode) {
        self.mode = mode;
    }

    /// The per-(channel, level) terms of the last `observe` or `act` (what FQI's features
    /// phi and min_u Q need).
    pub fn last_terms(&self) -> &[ChannelTerms] {
        &self.terms
    }

    /// The servo terms of current features `y` (standardized pyramid) against the goal: the
    /// first half of [`ServoPolicy::act`], kept as [`ServoPolicy::last_terms`]. Non-finite
    /// terms (NaN/inf features) are an error, never a silent u = 0 later.
    pub fn observe(&mut self, y: &FeaturePyramid) -> Result<&[ChannelTerms]> {
        let mut goal = self
            .goal
            .as_ref()
            .ok_or_else(|| invalid("servo goal", "not set: call set_goal first"))?;
        let window = self.window.as_ref().map(|(_, w)| w);
        match &mut self.feedforward {
            Some(st) => {
                // Checked before the feedforward copies y (servo_terms_windowed checks it too).
                self.model.expect_input("servo features y", y)?;
                st.observe(y, goal);
                goal = &st.goal;
                // The terms keep the model's term maps at y: `applied` predicts from them.
                self.model.servo_terms_keeping_maps(
                    y,
                    goal,
                    window,
                    &mut self.terms,
                    &mut st.maps,
                    Parallelism::Auto,
                )?;
            }
            None => self.model.servo_terms_windowed(
                y,
                goal,
                window,
                &mut self.terms,
                Parallelism::Auto,
            )?,
        }
        if let Some(k) = self
            .terms
            .iter()
            .position(|t| !t.zz.is_finite() || !t.jj.iter().chain(&t.jz).all(|v| v.is_finite()))
        {
            return Err(invalid(
                "servo features y",
                format!("non-finite values in (channel, level) #{k}"),
            ));
        }
        Ok(&self.terms)
    }

    /// The action for the last observed terms, in f64: the second half of
    /// [`ServoPolicy::act`] (which rounds it to f32).
    pub fn action(&self) -> Result<[f64; 4]> {
        Ok(servo_action(
            &self.terms,
            &self.theta.w,
            &self.theta.lambda,
            self.mode,
        )?)
    }

    /// The normalized action in [-1, 1]^4 for current features `y` (standardized pyramid).
    pub fn act(&mut self, y: &FeaturePyramid) -> Result<[f32; 4]> {
        self.observe(y)?;
        let u = self.action()?;
        self.applied(&u)?;
        Ok(u.map(|v| v as f32))
    }

    /// [`ServoPolicy::act`] on an RGB image: pixel features, standardization, pyramid, servo.
    pub fn act_from_image(&mut self, rgb: &[u8], width: usize, height: usize) -> Result<[f32; 4]> {
        self.pixel_pyramid(rgb, width, height)?;
        let cur = std::mem::replace(&mut self.current, FeaturePyramid { levels: Vec::new() });
        let r = self.act(&cur);
        self.current = cur;
        r
    }

    fn pixel_pyramid(&mut self, rgb: &[u8], width: usize, height: usize) -> Result<()> {
        let l0 = &self.model.levels[0];
        if self.model.channels != 3 || (l0.height, l0.width) != (FEATURE_SIZE, FEATURE_SIZE) {
            return Err(invalid(
                "image input",
                "this servo's model does not use 3-channel 32x32 pixel features",
            ));
        }
        pixel_features_into(rgb, width, height, &mut self.raw)?;
        match &self.standardizer {
            Some(s) => self.current.rebuild(&self.raw, s),
            None => self.current.rebuild(&self.raw, &self.identity),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bilinear::Variant;
    use crate::servo::NormalEquations;
    use crate::testing::{random_model, random_pyramid};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn setup(rng: &mut ChaCha8Rng) -> (BilinearDynamics, FeaturePyramid, FeaturePyramid) {
        let sizes = [(8, 8), (4, 4)];
        let m = random_model(rng, 2, &sizes, Variant::LocallyConnected, 3, 0.3);
        let y = random_pyramid(rng, 2, &sizes, 1.0);
        let ys = random_pyramid(rng, 2, &sizes, 1.0);
        (m, y, ys)
    }

    /// The servo objective through predict(): independent of servo_terms and the normal equations.
    fn objective(
        m: &BilinearDynamics,
        theta: &Theta,
        y: &FeaturePyramid,
        ys: &FeaturePyramid,
        u: &[f32; 4],
    ) -> f64 {
        objective_windowed(m, theta, y, ys, u, None)
    }

    /// [`objective`] with each position's squared error weighed by a window's weights.
    fn objective_windowed(
        m: &BilinearDynamics,
        theta: &Theta,
        y: &FeaturePyramid,
        ys: &FeaturePyramid,
        u: &[f32; 4],
        window: Option<&WindowWeights>,
    ) -> f64 {
        let p = m.predict(y, u).unwrap();
        let mut s = 0.0;
        for l in 0..m.n_levels() {
            let weight = |i: usize| window.map_or(1.0, |w| (w.levels[l][i] as f64).powi(2));
            for c in 0..m.channels {
                let e: f64 = p
                    .map(c, l)
                    .iter()
                    .zip(ys.map(c, l))
                    .enumerate()
                    .map(|(i, (a, b))| weight(i) * ((a - b) as f64).powi(2))
                    .sum();
                s += theta.w[crate::features::cl_index(c, l, m.channels)] * e
                    / p.map(c, l).len() as f64;
            }
        }
        s + (0..4)
            .map(|j| theta.lambda[j] * (u[j] as f64).powi(2))
            .sum::<f64>()
    }

    #[test]
    fn exact_servo_beats_every_point_of_a_dense_grid() {
        let mut rng = ChaCha8Rng::seed_from_u64(60);
        for _ in 0..3 {
            let (m, y, ys) = setup(&mut rng);
            let theta = Theta {
                w: (0..4).map(|_| rng.random_range(0.1..2.0)).collect(),
                lambda: [0.01, 0.02, 0.0, 0.05],
            };
            let mut servo = ServoPolicy::new(m.clone(), theta.clone(), BoxMode::Exact).unwrap();
            servo.set_goal(&ys).unwrap();
            let u = servo.act(&y).unwrap();
            assert!(u.iter().all(|v| v.abs() <= 1.0));
            let best = objective(&m, &theta, &y, &ys, &u);
            let g: Vec<f32> = (0..9).map(|i| -1.0 + 0.25 * i as f32).collect();
            for &a in &g {
                for &b in &g {
                    for &c in &g {
                        for &d in &g {
                            let o = objective(&m, &theta, &y, &ys, &[a, b, c, d]);
                            assert!(
                                best <= o + 1e-5 * (1.0 + o),
                                "grid point {:?} beats the servo: {o} < {best}",
                                [a, b, c, d]
                            );
                        }
                    }
                }
            }
            // Clip mode: the unconstrained minimiser (zero gradient of the independent
            // objective), clipped.
            let mut clip = ServoPolicy::new(m.clone(), theta.clone(), BoxMode::Clip).unwrap();
            clip.set_goal(&ys).unwrap();
            let uc = clip.act(&y).unwrap();
            let free =
                NormalEquations::accumulate(clip.last_terms(), &theta.w, &theta.lambda).unwrap();
            let uf = free.h.lu().solve(&free.g).unwrap();
            let uf32: [f32; 4] = std::array::from_fn(|j| uf[j] as f32);
            for j in 0..4 {
                let (mut p, mut q) = (uf32, uf32);
                p[j] += 1e-2;
                q[j] -= 1e-2;
                let d = (objective(&m, &theta, &y, &ys, &p) - objective(&m, &theta, &y, &ys, &q))
                    / 2e-2;
                assert!(d.abs() < 1e-3, "gradient {d} at the unconstrained solution");
                assert!((uc[j] - uf32[j].clamp(-1.0, 1.0)).abs() < 1e-5);
            }
        }
    }

    /// A windowed servo's terms are the objective through predict() with every position's
    /// squared error weighted by the window (m = sqrt-weight^2), and the window changes the
    /// action; an invalid window is refused and leaves the servo as it was.
    #[test]
    fn a_windowed_servo_weighs_each_position_by_its_window() {
        let mut rng = ChaCha8Rng::seed_from_u64(72);
        let (m, y, ys) = setup(&mut rng);
        let win = Window::centered(0.2).unwrap();
        let weights = win.pyramid_weights(&m.level_sizes());
        let theta = Theta {
            w: (0..m.n_cl()).map(|_| rng.random_range(0.1..2.0)).collect(),
            lambda: [0.01, 0.02, 0.0, 0.05],
        };
        let mut servo = ServoPolicy::new(m.clone(), theta.clone(), BoxMode::Clip).unwrap();
        servo.set_goal(&ys).unwrap();
        let plain = servo.act(&y).unwrap();
        let bad = Window {
            sigma: 0.2,
            center: [1.5, 0.5],
            growth: 1.0,
        };
        assert!(servo.set_window(Some(bad)).is_err());
        assert_eq!(servo.spec().window, None, "a refused window leaves none");
        servo.set_window(Some(win)).unwrap();
        assert_eq!(servo.spec().window, Some(win));
        let windowed = servo.act(&y).unwrap();
        assert_ne!(plain, windowed);
        let terms = servo.last_terms().to_vec();
        for _ in 0..5 {
            let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let want = objective_windowed(&m, &theta, &y, &ys, &u, Some(&weights));
            let u64: [f64; 4] = u.map(|v| v as f64);
            let got: f64 = terms
                .iter()
                .zip(&theta.w)
                .map(|(t, w)| w * t.error(&u64))
                .sum::<f64>()
                + (0..4)
                    .map(|j| theta.lambda[j] * u64[j] * u64[j])
                    .sum::<f64>();
            assert!(
                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "{got} vs {want}"
            );
        }
        // Clearing the window gives the paper's servo back.
        servo.set_window(None).unwrap();
        assert_eq!(servo.act(&y).unwrap(), plain);
    }

    #[test]
    fn observe_then_action_is_act_and_follows_theta_and_mode() {
        // What the pipeline's rollouts do (observe once, then act under each policy's theta
        // and box mode) is exactly `act`, and the terms are the model's servo terms.
        let mut rng = ChaCha8Rng::seed_from_u64(71);
        let (m, y, ys) = setup(&mut rng);
        let mut servo = ServoPolicy::new(m.clone(), Theta::ones(m.n_cl()), BoxMode::Clip).unwrap();
        assert!(servo.observe(&y).is_err(), "no goal yet");
        servo.set_goal(&ys).unwrap();
        let terms = servo.observe(&y).unwrap().to_vec();
        let mut want = vec![ChannelTerms::default(); m.n_cl()];
        m.servo_terms(&y, &ys, &mut want).unwrap();
        assert_eq!(terms, want);
        let mut theta = Theta::ones(m.n_cl());
        theta.w[0] = 3.0;
        theta.lambda = [0.01; 4];
        for mode in [BoxMode::Clip, BoxMode::Exact] {
            servo.set_theta(theta.clone()).unwrap();
            servo.set_mode(mode);
            let u = servo.action().unwrap();
            assert_eq!(
                u,
                crate::servo::servo_action(&terms, &theta.w, &theta.lambda, mode).unwrap()
            );
            assert_eq!(servo.act(&y).unwrap(), u.map(|v| v as f32));
        }
    }

    #[test]
    fn the_feedforward_servos_on_the_goal_minus_the_mean_residual() {
        // With the feedforward, step t's action is the plain servo's for the goal
        // y* - gain R_t, R the exponential mean of y_t - f(y_{t-1}, u_{t-1}); a new goal
        // clears it.
        let mut rng = ChaCha8Rng::seed_from_u64(73);
        let (m, y0, ys) = setup(&mut rng);
        let (_, y1, y2) = setup(&mut rng);
        let ff = Feedforward {
            rate: 0.25,
            gain: 0.8,
        };
        let theta = Theta::ones(m.n_cl());
        let spec = ServoSpec {
            feedforward: Some(ff),
            ..ServoSpec::paper()
        };
        let mut servo = ServoPolicy::new(m.clone(), theta.clone(), spec).unwrap();
        assert_eq!(servo.spec(), spec);
        let mut plain = ServoPolicy::new(m.clone(), theta, BoxMode::Clip).unwrap();
        let shifted = |mean: &FeaturePyramid| {
            let mut g = ys.clone();
            for (gl, ml) in g.levels.iter_mut().zip(&mean.levels) {
                for (a, b) in gl.data.iter_mut().zip(&ml.data) {
                    *a -= ff.gain as f32 * b;
                }
            }
            g
        };
        let resid = |y: &FeaturePyramid, prev: &FeaturePyramid, u: &[f32; 4]| {
            let mut r = y.clone();
            let p = m.predict(prev, u).unwrap();
            for (rl, pl) in r.levels.iter_mut().zip(&p.levels) {
                for (a, b) in rl.data.iter_mut().zip(&pl.data) {
                    *a -= b;
                }
            }
            r
        };
        servo.set_goal(&ys).unwrap();
        plain.set_goal(&ys).unwrap();
        // The first step has no residual yet: the plain servo.
        let u0 = servo.act(&y0).unwrap();
        assert_eq!(u0, plain.act(&y0).unwrap());
        // The second servos on y* - gain r1 (the mean starts with the first residual).
        let r1 = resid(&y1, &y0, &u0);
        let u1 = servo.act(&y1).unwrap();
        plain.set_goal(&shifted(&r1)).unwrap();
        let want1 = plain.act(&y1).unwrap();
        // The third on y* - gain (r1 + rate (r2 - r1)).
        let r2 = resid(&y2, &y1, &u1);
        let mut mean = r1.clone();
        for (ml, rl) in mean.levels.iter_mut().zip(&r2.levels) {
            for (a, b) in ml.data.iter_mut().zip(&rl.data) {
                *a += ff.rate as f32 * (b - *a);
            }
        }
        let u2 = servo.act(&y2).unwrap();
        plain.set_goal(&shifted(&mean)).unwrap();
        let want2 = plain.act(&y2).unwrap();
        for (got, want) in [(u1, want1), (u2, want2)] {
            for j in 0..4 {
                assert!((got[j] - want[j]).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        }
        assert_ne!(u1, u0, "the residual moved the servo");
        // A new goal is a new episode: no residual.
        servo.set_goal(&ys).unwrap();
        assert_eq!(servo.act(&y0).unwrap(), u0);
        // observe() callers say which action was applied; twice without an observation is
        // an error, not a stale prediction.
        servo.observe(&y1).unwrap();
        servo.applied(&[0.1, 0.0, -0.2, 0.3]).unwrap();
        assert!(servo.applied(&[0.0; 4]).is_err());
        // Without a feedforward, applied() does nothing.
        plain.applied(&[0.0; 4]).unwrap();
        // predict_into is predict.
        let mut out = y0.clone();
        m.predict_into(&y1, &[0.3, -0.1, 0.2, 0.05], &mut out)
            .unwrap();
        assert_eq!(out, m.predict(&y1, &[0.3, -0.1, 0.2, 0.05]).unwrap());
    }

    #[test]
    fn a_feedforward_out_of_range_is_refused() {
        assert_eq!(Feedforward::from_rate(0.0).unwrap(), None);
        assert_eq!(
            Feedforward::from_rate(0.2).unwrap(),
            Some(Feedforward {
                rate: 0.2,
                gain: 1.0
            })
        );
        for rate in [-0.1, 1.5, f64::NAN, 1e-4] {
            assert!(Feedforward::from_rate(rate).is_err(), "{rate}");
        }
        let (m, _, _) = setup(&mut ChaCha8Rng::seed_from_u64(1));
        let mut s = ServoPolicy::new(m.clone(), Theta::ones(m.n_cl()), BoxMode::Clip).unwrap();
        for bad in [
            Feedforward {
                rate: 0.5,
                gain: 5.0,
            },
            Feedforward {
                rate: 0.5,
                gain: f64::INFINITY,
            },
        ] {
            let e = s.set_feedforward(Some(bad)).unwrap_err().to_string();
            assert!(e.contains("gain"), "{e}");
        }
        assert_eq!(s.spec(), ServoSpec::paper());
    }

    #[test]
    fn goal_equal_to_a_still_prediction_gives_zero_action() {
        // If y* = f(y, 0), u = 0 is optimal (z = 0 so g = 0).
        let mut rng = ChaCha8Rng::seed_from_u64(61);
        let (m, y, _) = setup(&mut rng);
        let (f0, _) = m.jacobian(&y).unwrap();
        let mut servo = ServoPolicy::new(m.clone(), Theta::ones(m.n_cl()), BoxMode::Clip).unwrap();
        servo.set_goal(&f0).unwrap();
        let u = servo.act(&y).unwrap();
        assert!(u.iter().all(|v| v.abs() < 1e-5), "{u:?}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(62);
        let (m, y, ys) = setup(&mut rng);
        assert!(ServoPolicy::new(m.clone(), Theta::ones(3), BoxMode::Clip).is_err());
        let mut neg = Theta::ones(4);
        neg.lambda[0] = -1.0;
        assert!(ServoPolicy::new(m.clone(), neg, BoxMode::Clip).is_err());
        let mut s = ServoPolicy::new(m, Theta::ones(4), BoxMode::Clip).unwrap();
        assert!(s.act(&y).is_err(), "no goal yet");
        s.set_goal(&ys).unwrap();
        let mut wrong = y.clone();
        wrong.levels.pop();
        assert!(s.act(&wrong).is_err());
        assert!(
            s.act_from_image(&[0u8; 128 * 128 * 3], 128, 128).is_err(),
            "not a pixel model"
        );
    }

    #[test]
    fn models_that_would_index_out_of_bounds_are_errors() {
        let img: Vec<u8> = (0..128 * 128 * 3).map(|i| (i % 251) as u8).collect();
        // Levels that are not halvings (what a corrupt header once produced): the image
        // path's pooling would read past level 0.
        let bad = BilinearDynamics {
            variant: Variant::LocallyConnected,
            n_f: 1,
            channels: 3,
            levels: [(32, 32), (32, 32)]
                .iter()
                .map(|&(h, w)| crate::bilinear::LevelModel {
                    height: h,
                    width: w,
                    w: vec![0.0; 3 * h * 5 * w],
                    b: vec![0.0; 3 * h * 5 * w],
                })
                .collect(),
        };
        let e = ServoPolicy::new(bad, Theta::ones(6), BoxMode::Clip).unwrap_err();
        assert!(e.to_string().contains("half"), "{e}");
        // Weights with a NaN: refused up front rather than acting as u = 0.
        let mut rng = ChaCha8Rng::seed_from_u64(64);
        let sizes = [(32, 32), (16, 16), (8, 8)];
        let mut m =
            BilinearDynamics::glorot(3, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
        let good = m.clone();
        m.levels[2].w[11] = f32::NAN;
        let e = ServoPolicy::new(m, Theta::ones(9), BoxMode::Clip).unwrap_err();
        assert!(e.to_string().contains("level 2"), "{e}");
        // A model corrupted after construction (fields are public): the step reports it.
        let mut s = ServoPolicy::new(good, Theta::ones(9), BoxMode::Clip).unwrap();
        s.set_goal_image(&img, 128, 128).unwrap();
        let mut broken = (*s.model).clone();
        broken.levels[0].b[3] = f32::INFINITY;
        s.model = Arc::new(broken);
        assert!(s.act_from_image(&img, 128, 128).is_err());
        let mut shrunk = (*s.model).clone();
        shrunk.levels[1].w.truncate(10);
        s.model = Arc::new(shrunk);
        assert!(s.act_from_image(&img, 128, 128).is_err());
    }

    #[test]
    fn image_path_equals_feature_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(63);
        let sizes = [(32, 32), (16, 16), (8, 8)];
        let m =
            BilinearDynamics::glorot(3, &sizes, Variant::LocallyConnected, 5, &mut rng).unwrap();
        let std = Standardizer {
            mean: vec![120.0, 110.0, 100.0],
            std: vec![60.0, 50.0, 40.0],
        };
        let img = |rng: &mut ChaCha8Rng| {
            (0..128 * 128 * 3)
                .map(|_| rng.random::<u8>())
                .collect::<Vec<u8>>()
        };
        let (goal, cur) = (img(&mut rng), img(&mut rng));
        let mut a = ServoPolicy::new(m.clone(), Theta::ones(9), BoxMode::Clip)
            .unwrap()
            .with_standardizer(std.clone())
            .unwrap();
        a.set_goal_image(&goal, 128, 128).unwrap();
        let ua = a.act_from_image(&cur, 128, 128).unwrap();
        let pyr = |im: &[u8]| {
            FeaturePyramid::build(
                &crate::features::pixel_features(im, 128, 128).unwrap(),
                &std,
                3,
            )
            .unwrap()
        };
        let mut b = ServoPolicy::new(m, Theta::ones(9), BoxMode::Clip).unwrap();
        b.set_goal(&pyr(&goal)).unwrap();
        assert_eq!(ua, b.act(&pyr(&cur)).unwrap());
        assert!(ua.iter().any(|&v| v != 0.0));
    }
}
