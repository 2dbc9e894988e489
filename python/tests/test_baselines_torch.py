"""The Python baselines of issue 9 on torch: the torch servo against the Rust servo, the
batched episode runner against the Rust evaluation, and every TRPO variant on a tiny budget."""

import numpy as np
import pytest
from conftest import ZeroPolicy, require

torch = require("torch")
sb3_contrib = require("sb3_contrib")

import vservo  # noqa: E402
from vservo import _core  # noqa: E402
from vservo.baselines import episodes as ep  # noqa: E402
from vservo.baselines import servo_torch as st  # noqa: E402

pytestmark = pytest.mark.torch

TINY = {"horizon": 10}


def _features_and_goals(data):
    imgs = data.images  # (N, T+1, H, W, 3)
    n, t1 = imgs.shape[:2]
    f = vservo.pixel_features(imgs[:, 1:].reshape((-1,) + imgs.shape[2:]))
    g = vservo.pixel_features(np.repeat(imgs[:, 0], t1 - 1, axis=0))
    return f, g



# ------------------------------------------------------------------------------- torch servo


def test_torch_servo_equals_rust_servo(tiny_data, tiny_model):
    f, g0 = _features_and_goals(tiny_data)
    rng = np.random.default_rng(1)
    # The second case (goals 4x brighter, lambda small) saturates some actions: the clipping
    # is compared too. The third flies the servo's spatial window (the terms come windowed).
    us = []
    for brighter, scale, window in ((1.0, 1.0, 0.0), (4.0, 1e-3, 0.0), (1.0, 1.0, 0.2)):
        g = g0 * np.float32(brighter)
        spec = {"mode": "clip", "window": window, "feedforward": 0.0}
        zz, jz, jj = st.servo_terms(tiny_model, f, g, spec)
        assert zz.shape == (len(f), tiny_model.n_cl)
        assert jj.shape == (len(f), tiny_model.n_cl, 10)
        w = rng.uniform(0.0, 2.0, tiny_model.n_cl)
        lam = rng.uniform(0.0, 1.0, 4) * scale
        u = st.servo_action(torch.from_numpy(jz), torch.from_numpy(jj), torch.from_numpy(w),
                            torch.from_numpy(lam)).numpy()
        th = vservo.Theta(w.tolist(), lam.tolist())
        rust = np.stack([vservo.ServoPolicy(tiny_model, th, g[i], servo=spec).act(f[i])
                         for i in range(len(f))])
        np.testing.assert_allclose(u, rust, rtol=0, atol=1e-5)
        assert np.abs(u).max() <= 1.0
        us.append(u)
        if window:  # the window changes the servo (else this case proves nothing)
            plain = st.servo_terms(tiny_model, f, g)  # the default: the paper's servo
            u0 = st.servo_action(torch.from_numpy(plain[1]), torch.from_numpy(plain[2]),
                                 torch.from_numpy(w), torch.from_numpy(lam)).numpy()
            assert np.abs(u0 - u).max() > 1e-3
    assert (np.abs(us[1]) == 1.0).any(), "the second case should saturate some actions"


def test_torch_servo_is_the_minimiser_and_differentiable(tiny_data, tiny_model):
    f, g = _features_and_goals(tiny_data)
    zz, jz, jj = (torch.from_numpy(a) for a in st.servo_terms(tiny_model, f[:8], g[:8]))
    w = torch.rand(tiny_model.n_cl, dtype=torch.float64) + 0.5
    lam = torch.rand(4, dtype=torch.float64) + 0.1
    u = st.servo_action(jz, jj, w, lam, clip=False)
    # The objective is a convex quadratic: any perturbation of its minimiser increases it.
    base = st.servo_objective(zz, jz, jj, w, lam, u)
    for d in torch.eye(4, dtype=torch.float64):
        for s in (1e-3, -1e-3):
            assert (st.servo_objective(zz, jz, jj, w, lam, u + s * d) > base).all()
    # Gradients with respect to the weights match finite differences.
    assert torch.autograd.gradcheck(
        lambda w_, l_: st.servo_action(jz, jj, w_, l_, clip=False),
        (w.clone().requires_grad_(), lam.clone().requires_grad_()))


def test_torch_servo_singular_system_gives_zero():
    jz = torch.ones(2, 1, 4, dtype=torch.float64)
    jj = torch.zeros(2, 1, 10, dtype=torch.float64)
    u = st.servo_action(jz, jj, torch.ones(1, dtype=torch.float64),
                        torch.zeros(4, dtype=torch.float64))
    assert torch.equal(u, torch.zeros(2, 4, dtype=torch.float64))


# --------------------------------------------------------------------- episodes vs the Rust


def test_python_episodes_equal_the_rust_evaluation(tiny_model):
    """The batched runner (zero action, and the servo with theta = 1 solved in torch) gives the
    Rust evaluation's trajectory costs on the same seeds (SPEC 7)."""
    task = {"horizon": 20}
    seeds = [ep.TEST_BASE + i for i in range(3)]
    rust0 = vservo.evaluate(tiny_model, None, car_set="novel", seeds=seeds, task=task,
                            progress=False, servo="paper").costs
    zero = ep.run_episodes(ZeroPolicy(), [ep.Episode("novel", s) for s in seeds], n_envs=2, task=task)
    np.testing.assert_allclose(zero.costs, rust0, rtol=1e-9)
    theta = vservo.Theta.ones(tiny_model.n_cl)
    rust1 = vservo.evaluate(tiny_model, theta, car_set="train", seeds=seeds, task=task,
                            progress=False, servo="paper").costs
    py1 = ep.run_episodes(_TorchServo(tiny_model), [ep.Episode("train", s) for s in seeds],
                          n_envs=2, task=task)
    np.testing.assert_allclose(py1.costs, rust1, rtol=1e-4)
    assert not np.allclose(rust1, rust0)  # the servo acts


class _TorchServo:
    def __init__(self, model):
        from vservo.baselines.trpo import ServoTermsObs

        self.obs = ServoTermsObs(model, servo="paper")
        self.w = torch.ones(model.n_cl, dtype=torch.float64)
        self.lam = torch.ones(4, dtype=torch.float64)

    def act(self, step):
        o = self.obs.build(step)
        return st.servo_action(torch.from_numpy(o["jz"]), torch.from_numpy(o["jj"]), self.w,
                               self.lam).numpy()


# -------------------------------------------------------------------------------------- TRPO



@pytest.mark.parametrize("variant", ["servo", "position", "pixels", "features"])
def test_each_trpo_variant_trains_counts_and_runs_an_episode(variant, tiny_model):
    from vservo.baselines import trpo

    torch.set_num_threads(1)
    kw = {}
    if variant == "servo":
        kw["model"] = tiny_model
    if variant == "features":
        from vservo.features import EfficientNetLite0

        kw["features"] = EfficientNetLite0("block1", pretrained=False)
        kw["standardizer"] = vservo.Standardizer([0.0] * 16, [1.0] * 16)
    cfg = trpo.TrpoConfig(iterations=2, samples_per_iter=32, n_envs=4, n_test=1, task=TINY,
                          checkpoints=(1,), critic_batch=16, pixel_size=32, validate_every=2)
    r = trpo.train(variant, cfg, progress=False, **kw)
    assert r.extra["samples"] == 64
    # Every sample belongs to a counted trajectory; no trajectory is longer than the horizon.
    assert 64 / TINY["horizon"] <= r.extra["trajectories"] <= 64
    assert [h.iteration for h in r.history] == [0, 1, 2]
    assert [c["iteration"] for c in r.checkpoints] == [1, 2]
    assert [h.validation is not None for h in r.history] == [True, False, True]
    assert r.validation_trajectories == 20 and r.test_trajectories == 4
    for c in r.checkpoints:
        assert np.isfinite(c["train"]["mean"]) and np.isfinite(c["novel"]["mean"])
    policy = trpo.SB3BatchPolicy(r.extra["policy"], r.extra["builder_fn"]())
    out = ep.run_episodes(policy, [ep.Episode("novel", ep.TEST_BASE + 5)], n_envs=1, task=TINY)
    assert out.steps >= 1 and np.isfinite(out.costs[0])
    if variant == "servo":
        # The deterministic policy is the Rust servo with the learned theta (what is tested).
        pol = r.extra["policy"]
        assert r.checkpoints[-1]["theta"]["w"] == pytest.approx(list(pol.theta().w))
        with torch.no_grad():  # any theta, not only what two tiny updates reached
            pol.servo_sqrt_w.uniform_(0.3, 1.5)
            pol.servo_sqrt_lambda.uniform_(0.3, 1.5)
        th = pol.theta()
        vt = _core.VecTask(1, TINY)
        vt.reset([0], ["train"], [ep.TEST_BASE])
        vt.step(np.array([[0.3, -0.2, 0.1, 0.2]], np.float32))
        step = ep.Step(vt.observations(), vt.goals(), vt.truth(), np.ones(1, bool),
                       np.ones(1, bool), [None], vt)
        a = policy.act(step)[0]
        f = vservo.pixel_features(vt.observations())[0]
        g = vservo.pixel_features(vt.goals())[0]
        # ... under the servo the run flew (None: the base config's), recorded resolved.
        assert r.config["servo"] == vservo.default_params()["config"]["servo"]
        rust = vservo.ServoPolicy(tiny_model, th, g, servo=r.config["servo"])
        np.testing.assert_allclose(a, rust.act(f), atol=1e-5)
    else:
        assert r.config["servo"] is None


@pytest.mark.parametrize("feedforward", [0.0, 0.2])
def test_trpo_on_the_servo_weights_under_a_window_flies_the_windowed_servo(tiny_model,
                                                                           feedforward):
    """``TrpoConfig.servo`` (a window, and a feedforward): the policy mean and the tests are
    the Rust servo under that spec, step after step (the feedforward carries state)."""
    from vservo.baselines import trpo

    torch.set_num_threads(1)
    sigma = 0.2
    # The str form; the run records the spec resolved, as a dict.
    spec = f"window={sigma},feedforward={feedforward}"
    cfg = trpo.TrpoConfig(iterations=1, samples_per_iter=32, n_envs=4, n_test=2, task=TINY,
                          checkpoints=(1,), critic_batch=16, validate_every=0, servo=spec)
    r = trpo.train("servo", cfg, model=tiny_model, progress=False)
    assert r.config["servo"] == {"mode": "clip", "window": sigma, "feedforward": feedforward}
    assert cfg.servo == spec  # the caller's config is left as it was
    pol = r.extra["policy"]
    th = pol.theta()
    policy = trpo.SB3BatchPolicy(pol, r.extra["builder_fn"]())
    vt = _core.VecTask(1, TINY)
    vt.reset([0], ["train"], [ep.TEST_BASE])
    vt.step(np.array([[0.3, -0.2, 0.1, 0.2]], np.float32))
    rust = vservo.ServoPolicy(tiny_model, th, vt.goals()[0], servo=spec)
    plain = vservo.ServoPolicy(tiny_model, th, vt.goals()[0], servo="paper")
    differs = False
    for k in range(4):
        step = ep.Step(vt.observations(), vt.goals(), vt.truth(), np.array([k == 0]),
                       np.ones(1, bool), [None], vt)
        a = policy.act(step)[0]
        np.testing.assert_allclose(a, rust.act_image(vt.observations()[0]), atol=1e-5)
        differs |= np.abs(a - plain.act_image(vt.observations()[0])).max() > 1e-3
        vt.step(a[None])
    assert differs, "the window (and feedforward) changed nothing"
    # The checkpoint's test costs are the servo's under them.
    test = r.checkpoints[-1]
    for cs in ("train", "novel"):
        want = vservo.evaluate(tiny_model, th, car_set=cs, n=2, task=TINY, servo=r.config["servo"],
                               progress=False)
        assert test[cs]["mean"] == pytest.approx(float(np.mean(want.costs)), rel=1e-9)
    with pytest.raises(vservo.InvalidInputError, match="servo variant only"):
        trpo.train("position", trpo.TrpoConfig(iterations=1, servo={"window": sigma}),
                   progress=False)
    # The torch solve is the clip mode's; a bad spec is refused before any training.
    with pytest.raises(vservo.InvalidInputError, match="clip mode only"):
        trpo.train("servo", trpo.TrpoConfig(iterations=1, servo="mode=exact"), model=tiny_model,
                   progress=False)
    with pytest.raises(vservo.InvalidInputError, match='unknown key "windw"'):
        trpo.train("servo", trpo.TrpoConfig(iterations=1, servo="windw=0.1"), model=tiny_model,
                   progress=False)
