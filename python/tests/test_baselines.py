"""The Python baselines of issue 9 that need no torch: the servo terms' argument checks, the
IBVS law and its OpenCV point sources (lost cars included), the OpenCV budgets and the
sample-efficiency figure. The torch servo, the batched runner against the Rust evaluation and
TRPO are in test_baselines_torch.py."""

import json
import os

import numpy as np
import pytest
from conftest import ZeroPolicy, require

cv2 = require("cv2")

import vservo  # noqa: E402
from vservo import _core  # noqa: E402
from vservo.baselines import episodes as ep  # noqa: E402

TINY = {"horizon": 10}



# --------------------------------------------------------------------- servo terms


def test_servo_terms_checks_its_arguments(tiny_model):
    ok = np.zeros((2, 3, 32, 32), np.float32)
    with pytest.raises(vservo.InvalidInputError, match="goals"):
        _core.servo_terms(tiny_model, ok, np.zeros((3, 3, 32, 32), np.float32), "paper")
    with pytest.raises(vservo.InvalidInputError, match="features"):
        _core.servo_terms(tiny_model, ok.astype(np.float64), ok, "paper")
    bad = ok.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(vservo.InvalidInputError, match="non-finite"):
        _core.servo_terms(tiny_model, bad, ok, "paper")
    for sigma in ("-0.1", "nan", "5.0"):
        with pytest.raises(ValueError, match="sigma"):
            _core.servo_terms(tiny_model, ok, ok, f"window={sigma}")
    # One step's terms carry no state: a spec with a feedforward (the base config's, None,
    # has one) is refused, with where to go instead.
    for servo in (None, "window=0.125,feedforward=0.2"):
        with pytest.raises(ValueError, match="ServoTermsBatch"):
            _core.servo_terms(tiny_model, ok, ok, servo)


def test_servo_terms_under_a_window(tiny_model):
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 3, 32, 32)).astype(np.float32)
    g = rng.normal(size=(2, 3, 32, 32)).astype(np.float32)
    plain = _core.servo_terms(tiny_model, f, g, "paper")
    for a, b in zip(plain, _core.servo_terms(tiny_model, f, g, {"window": 0.0})):  # 0: none
        np.testing.assert_array_equal(a, b)
    win = _core.servo_terms(tiny_model, f, g, {"window": 0.15})
    for a, b in zip(win, _core.servo_terms(tiny_model, f, g, "window=0.15,feedforward=0")):
        np.testing.assert_array_equal(a, b)  # the str form is the same spec
    assert all(a.shape == b.shape for a, b in zip(plain, win))
    assert np.abs(win[0] - plain[0]).max() > 1e-3 * np.abs(plain[0]).max()
    # A window far wider than the image weighs every position ~1: the plain terms.
    for a, b in zip(plain, _core.servo_terms(tiny_model, f, g, {"window": 4.0})):
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-2 * np.abs(a).max())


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


# -------------------------------------------------------------------------- OpenCV sources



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
    zero = ep.run_episodes(ZeroPolicy(), episodes, n_envs=2, task=TINY)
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
    zero = ep.run_episodes(ZeroPolicy(), episodes, n_envs=1, task=TINY)
    pol = ocv.keypoint_policy("orb", 1.0, TINY, min_matches=10**6)
    r = ep.run_episodes(pol, episodes, n_envs=1, task=TINY)
    assert r.costs == zero.costs and pol.counters.blind == r.steps
    assert pol.sources[0].goal_keypoints > 0  # the goal image had car keypoints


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
    # A servo run under a spatial window is a servo of its own, beside the paper's: results
    # record the servo spec ("servo"), those before 2026-12-24 its window and feedforward
    # ("servo_window", "servo_feedforward"; docs/results/trpo-servo-window*), read alike.
    for k, config, name in [
            (4, {"servo_window": 0.125}, "servo-window-0.125"),
            (5, {"servo_window": 0.125, "servo_feedforward": 0.2}, "servo-window-0.125-ff-0.2"),
            (6, {"servo": {"mode": "clip", "window": 0.125, "feedforward": 0.0}},
             "servo-window-0.125"),
            (7, {"servo": {"mode": "clip", "window": {"sigma": 0.125, "center": [0.5, 0.5]},
                           "feedforward": 0.2}}, "servo-window-0.125-ff-0.2"),
            (8, {"servo": {"mode": "clip", "window": 0.0, "feedforward": 0.0}}, None)]:
        win = tmp_path / f"trpo-win{k}"
        win.mkdir()
        (win / "results.json").write_text(json.dumps(
            {"budget": "small", "variants": {"servo": {"checkpoints": cps, "config": config}}}))
        if name is None:  # the paper's servo is the plain servo: one variant twice
            with pytest.raises(vservo.InvalidInputError, match="more than one"):
                sample_efficiency(str(tmp_path / "fqi.json"), [str(trpo_dir), str(win)],
                                  str(tmp_path / f"fig{k}"))
            continue
        text = sample_efficiency(str(tmp_path / "fqi.json"), [str(trpo_dir), str(win)],
                                 str(tmp_path / f"fig{k}"))
        assert "TRPO servo:" in text and f"TRPO {name}:" in text, text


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


def test_trpo_reads_the_model_and_servo_of_a_run_bundle(tmp_path, tiny_model):
    """``baselines trpo --run DIR`` flies the model and the servo spec the run serves, read by
    Rust (``read_servo_bundle``), bundles of earlier runs (box mode "Clip", a full window,
    no key for none) included."""
    from vservo.baselines.trpo_experiment import bundled_servo, recorded_servo, servo_settings

    tiny_model.save(str(tmp_path / "m.safetensors"))
    servo = {"theta": None, "mode": "Clip"}
    bundle = {"format": "vservo-servo-bundle", "version": 1, "model": "m.safetensors",
              "features": "pixels", "fingerprint": "pixels", "serve": "fqi",
              "servos": {"fqi": dict(servo), "unweighted": dict(servo)}}
    bundle["servos"]["unweighted"]["window"] = {"sigma": 0.25, "center": [0.5, 0.5]}
    (tmp_path / "servo.json").write_text(json.dumps(bundle))
    b = bundled_servo(str(tmp_path))
    assert os.path.samefile(b["model"], tmp_path / "m.safetensors")
    assert b["servo"] == {"mode": "clip", "window": 0.0, "feedforward": 0.0}  # none served
    bundle["serve"] = "unweighted"
    (tmp_path / "servo.json").write_text(json.dumps(bundle))
    b = bundled_servo(str(tmp_path))
    assert b["method"] == "unweighted"
    assert b["servo"] == {"mode": "clip", "window": 0.25, "feedforward": 0.0}
    assert servo_settings(b["servo"]) == ("clip", 0.25, 0.0)
    with pytest.raises(vservo.InvalidInputError, match="not found"):
        bundled_servo(str(tmp_path / "nowhere"))
    # What a TRPO result records: the spec, or (before 2026-12-24) its window and feedforward.
    assert recorded_servo({"servo": b["servo"]}) == b["servo"]
    assert recorded_servo({"servo_window": 0.25}) == b["servo"]
    assert recorded_servo({"servo_window": None, "servo_feedforward": 0.2}) == {
        "mode": "clip", "window": 0.0, "feedforward": 0.2}
    assert recorded_servo({}) == {"mode": "clip", "window": 0.0, "feedforward": 0.0}


def test_servo_terms_batch_is_the_servos_terms_and_checks_its_arguments(tiny_model):
    rng = np.random.default_rng(3)
    f = rng.normal(size=(2, 3, 32, 32)).astype(np.float32)
    g = rng.normal(size=(2, 3, 32, 32)).astype(np.float32)
    b = _core.ServoTermsBatch(tiny_model, 2, {"window": 0.15})
    b.set_goals([0, 1], g)
    # Without a feedforward it has no state: the batch function's terms, step after step.
    for _ in range(2):
        for a, w in zip(b.terms(f), _core.servo_terms(tiny_model, f, g, {"window": 0.15})):
            np.testing.assert_allclose(a, w, rtol=1e-12, atol=1e-15)
        b.applied(np.zeros((2, 4), np.float32))
    # With one, the second step's terms move with the residual.
    fed = _core.ServoTermsBatch(tiny_model, 2, "window=0.15,feedforward=0.2")
    fed.set_goals([0, 1], g)
    first = fed.terms(f)
    fed.applied(np.full((2, 4), 0.3, np.float32))
    assert np.abs(fed.terms(f)[1] - first[1]).max() > 0
    fed.applied(np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match="observe"):
        fed.applied(np.zeros((2, 4), np.float32))  # no observation since the last action
    with pytest.raises(ValueError, match="n must be"):
        _core.ServoTermsBatch(tiny_model, 0)
    with pytest.raises(ValueError, match="out of range"):
        b.set_goals([5], g[:1])
    with pytest.raises(ValueError, match="features"):
        b.terms(f[:1])
    with pytest.raises(ValueError, match="goal"):
        _core.ServoTermsBatch(tiny_model, 1).terms(f[:1])  # None: the base config's servo
    with pytest.raises(ValueError, match="rate"):
        _core.ServoTermsBatch(tiny_model, 1, {"feedforward": 3.0})
