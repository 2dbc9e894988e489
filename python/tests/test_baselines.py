"""The Python baselines of issue 9: the torch servo against the Rust servo, the IBVS law and
its OpenCV point sources (lost cars included), the batched episode runner against the Rust
evaluation, and every TRPO variant on a tiny budget."""

import json

import numpy as np
import pytest
from conftest import require

torch = require("torch")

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
    # is compared too.
    for brighter, scale in ((1.0, 1.0), (4.0, 1e-3)):
        g = g0 * np.float32(brighter)
        zz, jz, jj = st.servo_terms(tiny_model, f, g)
        assert zz.shape == (len(f), tiny_model.n_cl)
        assert jj.shape == (len(f), tiny_model.n_cl, 10)
        w = rng.uniform(0.0, 2.0, tiny_model.n_cl)
        lam = rng.uniform(0.0, 1.0, 4) * scale
        u = st.servo_action(torch.from_numpy(jz), torch.from_numpy(jj), torch.from_numpy(w),
                            torch.from_numpy(lam)).numpy()
        th = vservo.Theta(w.tolist(), lam.tolist())
        rust = np.stack([vservo.ServoPolicy(tiny_model, th, g[i]).act(f[i]) for i in range(len(f))])
        np.testing.assert_allclose(u, rust, rtol=0, atol=1e-5)
        assert np.abs(u).max() <= 1.0
    assert (np.abs(u) == 1.0).any(), "the second case should saturate some actions"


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


def test_servo_terms_checks_its_arguments(tiny_model):
    ok = np.zeros((2, 3, 32, 32), np.float32)
    with pytest.raises(vservo.InvalidInputError, match="goals"):
        _core.servo_terms(tiny_model, ok, np.zeros((3, 3, 32, 32), np.float32))
    with pytest.raises(vservo.InvalidInputError, match="features"):
        _core.servo_terms(tiny_model, ok.astype(np.float64), ok)
    bad = ok.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(vservo.InvalidInputError, match="non-finite"):
        _core.servo_terms(tiny_model, bad, ok)


# --------------------------------------------------------------------------------- IBVS law


def test_quad_kinematics_and_ibvs_law():
    kin = _core.QuadKinematics()
    fx, fy, cx, cy = kin.intrinsics
    assert kin.dt == pytest.approx(0.1) and kin.high[0] == pytest.approx(10.0)
    c = kin.bbox_corners([50, 40, 69, 59])
    px = np.array([[50, 40], [70, 40], [70, 60], [50, 60]], np.float64)
    np.testing.assert_allclose(c, kin.pixels_to_normalized(px))
    np.testing.assert_allclose(c[0], [(50 - cx) / fx, (40 - cy) / fy])
    z = np.full(4, 30.0)
    u, unclipped, err = kin.ibvs_action(c, c, z, z, 1.0)
    assert err == 0.0 and np.array_equal(u, np.zeros(4))
    # Points right of the goal: the law yaws or moves the camera so that they move left.
    shifted = c + np.array([0.02, 0.0])
    u, unclipped, err = kin.ibvs_action(shifted, c, z, z, 0.5, "current")
    assert err > 0 and np.all(np.abs(u) <= 1) and np.abs(u).max() > 0
    l4 = kin.interaction_matrix(shifted, z)
    step = l4 @ (u * np.asarray(kin.high)) * kin.dt
    e = (shifted - c).ravel()
    assert np.linalg.norm(e + step) < np.linalg.norm(e)  # the linearized error shrinks
    with pytest.raises(vservo.InvalidInputError):
        kin.ibvs_action(c, c[:3], z, z[:3], 1.0)
    with pytest.raises(vservo.InvalidInputError, match="interaction"):
        kin.ibvs_action(c, c, z, z, 1.0, "sideways")
    with pytest.raises(vservo.InvalidInputError, match="depth"):
        kin.ibvs_action(c, c, -z, z, 1.0)


# --------------------------------------------------------------------- episodes vs the Rust


def test_python_episodes_equal_the_rust_evaluation(tiny_model):
    """The batched runner (zero action, and the servo with theta = 1 solved in torch) gives the
    Rust evaluation's trajectory costs on the same seeds (SPEC 7)."""
    task = {"horizon": 20}
    seeds = [ep.TEST_BASE + i for i in range(3)]
    rust0 = vservo.evaluate(tiny_model, None, car_set="novel", seeds=seeds, task=task,
                            progress=False).costs
    zero = ep.run_episodes(_Zero(), [ep.Episode("novel", s) for s in seeds], n_envs=2, task=task)
    np.testing.assert_allclose(zero.costs, rust0, rtol=1e-9)
    theta = vservo.Theta.ones(tiny_model.n_cl)
    rust1 = vservo.evaluate(tiny_model, theta, car_set="train", seeds=seeds, task=task,
                            progress=False).costs
    py1 = ep.run_episodes(_TorchServo(tiny_model), [ep.Episode("train", s) for s in seeds],
                          n_envs=2, task=task)
    np.testing.assert_allclose(py1.costs, rust1, rtol=1e-4)
    assert not np.allclose(rust1, rust0)  # the servo acts


class _Zero:
    def act(self, step):
        return np.zeros((step.n, 4), np.float32)


class _TorchServo:
    def __init__(self, model):
        from vservo.baselines.trpo import ServoTermsObs

        self.obs = ServoTermsObs(model)
        self.w = torch.ones(model.n_cl, dtype=torch.float64)
        self.lam = torch.ones(4, dtype=torch.float64)

    def act(self, step):
        o = self.obs.build(step)
        return st.servo_action(torch.from_numpy(o["jz"]), torch.from_numpy(o["jj"]), self.w,
                               self.lam).numpy()


# -------------------------------------------------------------------------- OpenCV sources

cv2 = pytest.importorskip("cv2")


@pytest.mark.parametrize("kind", ["csrt", "kcf", "orb", "sift", "akaze"])
def test_each_opencv_source_runs_a_short_episode(kind):
    from vservo.baselines import opencv as ocv

    pol = (ocv.tracker_policy(kind, 0.5, TINY) if kind in ocv.TRACKERS
           else ocv.keypoint_policy(kind, 0.5, TINY))
    r = ep.run_episodes(pol, [ep.Episode("train", ep.VALIDATION_BASE)], n_envs=1, task=TINY)
    assert r.steps == r.results[0].steps >= 1
    assert np.isfinite(r.costs[0])
    assert pol.counters.steps == r.steps
    if kind in ocv.TRACKERS:  # the car is tracked from the first frame on
        assert pol.counters.blind < r.steps
    assert not ocv.surf_available()  # SURF is not in these builds (so AKAZE takes its row)


def test_a_tracker_that_loses_the_car_gives_the_zero_action(monkeypatch):
    """Tracker failures (and degenerate boxes) are blind steps: the zero action, the episode
    going on to the end by the task's rules, so the cost is exactly the zero action's."""
    from vservo.baselines import opencv as ocv

    class Lost:
        def __init__(self, box):
            self.box = box

        def init(self, image, box):
            pass

        def update(self, image):
            return self.box

    episodes = [ep.Episode("train", ep.VALIDATION_BASE + i) for i in range(2)]
    zero = ep.run_episodes(_Zero(), episodes, n_envs=2, task=TINY)
    for box in [(False, (0, 0, 0, 0)), (True, (10.0, 10.0, 0.0, 5.0))]:
        monkeypatch.setattr(ocv, "_make_tracker", lambda kind, box=box: Lost(box))
        pol = ocv.tracker_policy("csrt", 1.0, TINY)
        r = ep.run_episodes(pol, episodes, n_envs=2, task=TINY)
        assert r.costs == zero.costs
        # Every step but the first (the initial box on the goal frame) is blind.
        assert pol.counters.blind == r.steps - len(episodes)
        assert sum(s.lost for s in pol.sources) == pol.counters.blind


def test_a_tracker_losing_the_car_for_real_ends_by_the_task_rules():
    """Drive the camera away from the car for a few steps with a real CSRT tracker running:
    no exception, and the episode ends by the task's own rules."""
    from vservo.baselines import opencv as ocv

    ibvs = ocv.tracker_policy("csrt", 1.0, {"horizon": 15})

    class AwayThenIbvs:
        def __init__(self):
            self.t = 0

        def act(self, step):
            u = ibvs.act(step)
            self.t += 1
            if self.t <= 6:
                u[:] = [0.0, 1.0, 0.0, 1.0]  # sideways and yawing: the car leaves the view
            return u

    r = ep.run_episodes(AwayThenIbvs(), [ep.Episode("train", ep.VALIDATION_BASE)], n_envs=1,
                        task={"horizon": 15})
    assert r.results[0].termination in ("out_of_view", "too_close", "horizon")
    assert np.isfinite(r.costs[0])


def test_too_few_keypoint_matches_give_the_zero_action():
    from vservo.baselines import opencv as ocv

    episodes = [ep.Episode("novel", ep.TEST_BASE)]
    zero = ep.run_episodes(_Zero(), episodes, n_envs=1, task=TINY)
    pol = ocv.keypoint_policy("orb", 1.0, TINY, min_matches=10**6)
    r = ep.run_episodes(pol, episodes, n_envs=1, task=TINY)
    assert r.costs == zero.costs and pol.counters.blind == r.steps
    assert pol.sources[0].goal_keypoints > 0  # the goal image had car keypoints


# -------------------------------------------------------------------------------------- TRPO

sb3_contrib = pytest.importorskip("sb3_contrib")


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
        np.testing.assert_allclose(a, vservo.ServoPolicy(tiny_model, th, g).act(f), atol=1e-5)


def test_sample_efficiency_figure_from_run_directories(tmp_path):
    from vservo.baselines.trpo_experiment import sample_efficiency

    def stats(m):
        return {"mean": m, "stderr": 0.1, "costs": [m]}

    fqi = {"config": {"features": "pixels"}, "results": [
        {"method": "unweighted", "training_trajectories": 0, "train_cars": stats(5.0),
         "novel_cars": stats(6.0)},
        {"method": "fqi", "training_trajectories": 20, "train_cars": stats(4.0),
         "novel_cars": stats(5.0)}]}
    (tmp_path / "fqi.json").write_text(json.dumps(fqi))
    cps = [{"iteration": i, "trajectories": n, "samples": 4000 * i, "train": stats(c),
            "novel": stats(c + 1)} for i, n, c in [(2, 90, 6.0), (50, 2100, 4.5)]]
    trpo_dir = tmp_path / "trpo"
    trpo_dir.mkdir()
    (trpo_dir / "results.json").write_text(json.dumps(
        {"budget": "small", "variants": {"servo": {"checkpoints": cps}}}))
    text = sample_efficiency(str(tmp_path / "fqi.json"), str(trpo_dir), str(tmp_path / "fig"))
    assert (tmp_path / "fig" / "sample_efficiency.png").stat().st_size > 10_000
    # Honest accounting: FQI's 20 training rollouts and its 3 validations of 10 episodes (a
    # results.json without `selection_trajectories` counts them from its config: S = 2).
    assert "50 trajectories (20 training rollouts + 30 validation rollouts)" in text, text
    assert "2100 trajectories (42x FQI's)" in text and "1.12x FQI's" in text
    assert "never matched" in text
    fqi["results"][1]["selection_trajectories"] = 110
    (tmp_path / "fqi.json").write_text(json.dumps(fqi))
    text = sample_efficiency(str(tmp_path / "fqi.json"), str(trpo_dir), str(tmp_path / "fig"))
    assert "130 trajectories (20 training rollouts + 110 validation rollouts)" in text, text
    # A further FQI run (another variant) is one more point, counted the same way.
    more = tmp_path / "s10.json"
    more.write_text(json.dumps(fqi))
    text = sample_efficiency(str(tmp_path / "fqi.json"), str(trpo_dir), str(tmp_path / "fig"),
                             more_fqi=[("S = 10", str(more))])
    assert "FQI, S = 10: 130 trajectories (20 training + 110 validation rollouts)" in text, text
    with pytest.raises(vservo.InvalidInputError, match="not found"):
        sample_efficiency(str(tmp_path / "fqi.json"), str(trpo_dir), str(tmp_path / "fig"),
                          more_fqi=[("x", str(tmp_path / "missing.json"))])
    del fqi["results"][1]["selection_trajectories"]
    (tmp_path / "fqi.json").write_text(json.dumps(fqi))
    # Variants from two run directories are drawn together; one variant twice is refused.
    other = tmp_path / "trpo-position"
    other.mkdir()
    (other / "results.json").write_text(json.dumps(
        {"budget": "small", "variants": {"position": {"checkpoints": cps}}}))
    text = sample_efficiency(str(tmp_path / "fqi.json"), [str(trpo_dir), str(other)],
                             str(tmp_path / "fig2"))
    assert "TRPO servo" in text and "TRPO position" in text
    with pytest.raises(vservo.InvalidInputError, match="more than one"):
        sample_efficiency(str(tmp_path / "fqi.json"), [str(trpo_dir), str(trpo_dir)],
                          str(tmp_path / "fig3"))


def test_opencv_budgets_give_the_documented_gain_grids():
    from vservo.baselines.experiments import OPENCV_BUDGETS, parse_gains
    from vservo.errors import InvalidInputError

    full = parse_gains(OPENCV_BUDGETS["full"]["gains"])
    small = parse_gains(OPENCV_BUDGETS["small"]["gains"])
    assert len(full) == 40 and full[0] == 0.05 and full[-1] == 2.0
    assert small == [0.25, 0.5, 1.0, 1.5, 2.0]
    assert set(small) <= set(full)
    assert OPENCV_BUDGETS["full"]["n_test"] == 100 and OPENCV_BUDGETS["small"]["n_test"] == 20
    assert parse_gains("0.5,1.5") == [0.5, 1.5]
    with pytest.raises(InvalidInputError):
        parse_gains("1:2")
