"""The method from Python: the same numbers as the Rust path, pluggable features, files,
the servo, and errors that are exceptions (never a crash)."""

import json
import math
import os
import pathlib
import re
import warnings

import numpy as np
import pytest

import vservo
from conftest import TINY_DATA, TINY_FQI, TINY_TASK, TINY_TRAIN


#: The paper's servo in its dict form (what ``ServoPolicy.servo`` gives back; 0.0: none), and
#: the base config's (the main job's: ``servo=None``).
PAPER = {"mode": "clip", "window": 0.0, "feedforward": 0.0}
MAIN_JOB = {"mode": "clip", "window": 0.0625, "feedforward": 0.2}


def _config():
    # Every key the run depends on is stated: the base config is the main job's (deep
    # features, 1,000 trajectories, a windowed servo with a feedforward).
    return {
        "features": "pixels",
        "servo": dict(PAPER),
        "methods": ["fqi"],
        "n_test": 2,
        "parallel": 4,
        "strips": 0,
        "task": TINY_TASK,
        "data": {k: TINY_DATA[k] for k in ("trajectories", "steps", "seed", "parallel")},
        "train": TINY_TRAIN,
        "fqi": TINY_FQI,
    }


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    res = vservo.run_pipeline(_config(), out=str(out / "run"), cache=str(out / "cache"),
                              progress=False)
    return out, res


def test_python_steps_give_exactly_the_theta_of_the_rust_pipeline(pipeline_run, tiny_model):
    out, res = pipeline_run
    rust_theta = res["results"][0]["theta"]
    r = vservo.fqi(tiny_model, task=TINY_TASK, parallel=4, progress=False, servo="paper",
                   **TINY_FQI)
    assert r.theta.w.tolist() == rust_theta["w"]
    assert r.theta.lambda_.tolist() == rust_theta["lambda"]
    # Every iteration agrees, including the learned theta's validation (not just the start).
    learned = r.history[-1]["theta"]
    assert learned["w"] != [1.0] * len(learned["w"]), "FQI must have moved theta"
    curve = [p["mean"] for p in res["results"][0]["curve"]]
    assert curve == [h["validation"]["mean"] for h in r.history]
    # ... and the file the run directory holds loads to the same theta.
    assert vservo.Theta.load(str(out / "run" / "theta-fqi.json")) == r.theta
    # The evaluation numbers agree too.
    ev = vservo.evaluate(tiny_model, r.theta, n=2, task=TINY_TASK, parallel=4, progress=False,
                         servo="paper")
    assert ev.costs == res["results"][0]["train_cars"]["costs"]


def test_a_run_directory_is_a_servo_bundle(pipeline_run, tiny_data):
    out, res = pipeline_run
    run = out / "run"
    bundle = json.loads((run / "servo.json").read_text())
    assert bundle["serve"] == "fqi" and bundle["features"] == "pixels"
    assert bundle["servos"]["fqi"]["theta"] == "theta-fqi.json"
    # Each servo records its spec beside its theta (the run's [servo]).
    assert {k: bundle["servos"]["fqi"][k] for k in PAPER} == PAPER
    # The servo loaded from the directory alone is the one built from its parts (the model
    # file's path is the bundle's, resolved against the run directory).
    model = vservo.BilinearDynamics.load(str(run / bundle["model"]))
    theta = vservo.Theta.load(str(run / "theta-fqi.json"))
    goal, frame = tiny_data.images[1, 0], tiny_data.images[1, 4]
    loaded = vservo.load_servo(str(run), goal)
    assert loaded.theta == theta and loaded.servo == PAPER
    assert np.array_equal(loaded.act_image(frame),
                          vservo.ServoPolicy(model, theta, goal, servo="paper").act_image(frame))
    with pytest.raises(vservo.VservoError, match="cem"):
        vservo.load_servo(str(run), goal, method="cem")
    with pytest.raises(vservo.VservoError, match="servo.json"):
        vservo.load_servo(str(out), goal)


def test_diagnose_reads_fqis_record_back_from_the_run_directory(pipeline_run, tiny_model):
    out, res = pipeline_run
    d = vservo.diagnose(str(out / "run"))
    fqi = res["results"][0]
    hist = fqi["fqi_history"]
    rows = d["rows"]
    # One row per validation (S + 1); the chosen one is the protocol's argmin.
    assert [r["validation"] for r in rows] == [h["validation"]["mean"] for h in hist]
    assert [r["score"] for r in rows] == [r["validation"] for r in rows]
    best = min(range(len(rows)), key=lambda i: rows[i]["validation"])
    assert [r["chosen"] for r in rows] == [i == best for i in range(len(rows))]
    assert rows[-1]["diagnostics"] is None
    for r, h in zip(rows[:-1], hist[:-1]):
        g = r["diagnostics"]
        assert g["n_samples"] == h["n_samples"] and g["alpha"] == h["fqi"][-1]["alpha"]
        assert 0.0 <= g["bellman_failure_share"] <= 1.0 and -1.0 <= g["mc_correlation"] <= 1.0
    assert "(chosen)" in d["table"] and d["plot"].endswith("fqi-diagnostics.png")
    assert (out / "run" / "fqi-diagnostics.png").stat().st_size > 1000
    # Honest accounting: S = 2 validations of 10 episodes after each theta, and the final one.
    assert fqi["selection_trajectories"] == (TINY_FQI["sampling_iters"] + 1) * 10
    with pytest.raises(vservo.VservoError, match="results.json"):
        vservo.diagnose(str(out))


def test_numpy_pixel_callable_reproduces_the_rust_pixel_features(tiny_data, tiny_model):
    rust = tiny_data.with_features(None, progress=False)
    py = tiny_data.with_features(vservo.pixel_features, progress=False)
    assert rust.feature_kind == py.feature_kind == "pixels"
    assert np.array_equal(rust.features, py.features)
    # Training on the callable's features gives the same model as on the Rust ones.
    m = vservo.train_dynamics(tiny_data, features=vservo.pixel_features, progress=False,
                              **TINY_TRAIN)
    ones = vservo.Theta.ones(m.n_cl)
    a = vservo.evaluate(m, ones, features=vservo.pixel_features, n=2, task=TINY_TASK,
                        parallel=4, progress=False)
    b = vservo.evaluate(tiny_model, ones, n=2, task=TINY_TASK, parallel=4, progress=False)
    assert a.costs == b.costs


def test_dataset_model_theta_files_round_trip(tmp_path, tiny_data, tiny_model):
    p = tmp_path / "data.safetensors"
    tiny_data.save(str(p))
    back = vservo.DynamicsDataset.load(str(p))
    assert np.array_equal(back.images, tiny_data.images)
    assert np.array_equal(back.actions, tiny_data.actions)
    assert back.images.shape == (6, 11, 128, 128, 3)
    m = tmp_path / "model.safetensors"
    tiny_model.save(str(m))
    loaded = vservo.BilinearDynamics.load(str(m))
    assert loaded.n_cl == tiny_model.n_cl == 9 and loaded.feature_kind == "pixels"
    f = vservo.pixel_features(tiny_data.images[0, :1])[0]
    for x, y in zip(loaded.pyramid(f), tiny_model.pyramid(f)):
        assert np.array_equal(x, y)
    t = vservo.Theta(np.linspace(0, 1, 9).tolist(), [1, 2, 3, 4])
    t.save(str(tmp_path / "theta.json"))
    assert vservo.Theta.load(str(tmp_path / "theta.json")) == t
    assert json.loads((tmp_path / "theta.json").read_text())["lambda"] == [1, 2, 3, 4]
    arr = vservo.DynamicsDataset.from_arrays(tiny_data.images, tiny_data.actions,
                                             tiny_data.car_models)
    assert arr.n_traj == 6 and arr.horizon == 10


def test_servo_acts_on_images_and_features_alike(tiny_data, tiny_model):
    goal = tiny_data.images[0, 0]
    frame = tiny_data.images[0, 3]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    # The paper's servo: without a feedforward an action depends on this frame alone.
    s = vservo.ServoPolicy(tiny_model, theta, goal, servo="paper")
    u_img = s.act_image(frame)
    u_feat = s.act(vservo.pixel_features(frame[None])[0])
    assert u_img.dtype == np.float32 and u_img.shape == (4,)
    assert np.array_equal(u_img, u_feat)
    assert np.all(np.abs(u_img) <= 1.0)
    # The goal itself needs no correction beyond the model's drift term; a different frame
    # gives a different action.
    assert not np.array_equal(s.act_image(goal), u_img)
    # A goal given as features is the same goal.
    s2 = vservo.ServoPolicy(tiny_model, theta, vservo.pixel_features(goal[None])[0],
                            servo="paper")
    assert np.array_equal(s2.act_image(frame), u_img)


def test_standardizer_fits_and_applies():
    rng = np.random.default_rng(0)
    x = (rng.normal(5.0, 2.0, (10, 2, 4, 4))).astype(np.float32)
    s = vservo.Standardizer.fit(x)
    z = s.apply(x)
    assert abs(float(z[:, 0].mean())) < 1e-5 and abs(float(z[:, 0].std()) - 1) < 1e-4
    assert s.mean.shape == (2,)


def test_bad_inputs_raise_documented_exceptions(tmp_path, tiny_data, tiny_model):
    env = vservo.CarFollowEnv(task={"horizon": 5})
    env.reset(seed=0)
    with pytest.raises(vservo.InvalidInputError):
        env.step(np.array([np.nan, 0, 0, 0], np.float32))
    with pytest.raises(ValueError):
        env.step(np.zeros(3, np.float32))
    s = vservo.ServoPolicy(tiny_model, None, tiny_data.images[0, 0])
    with pytest.raises(ValueError, match="uint8"):
        s.act_image(tiny_data.images[0, 0].astype(np.float32))
    with pytest.raises(ValueError, match=r"\(3, 32, 32\)"):
        s.act(np.zeros((3, 16, 16), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        s.act(np.full((3, 32, 32), np.nan, np.float32))
    with pytest.raises(ValueError, match="C-contiguous"):
        s.act(np.zeros((32, 32, 3), np.float32).transpose(2, 0, 1))
    with pytest.raises(FileNotFoundError) as e:
        vservo.BilinearDynamics.load(str(tmp_path / "missing.safetensors"))
    assert isinstance(e.value, vservo.VservoError)
    m = tmp_path / "m.safetensors"
    tiny_model.save(str(m))
    data = m.read_bytes()
    (tmp_path / "t.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(vservo.FileFormatError):
        vservo.BilinearDynamics.load(str(tmp_path / "t.safetensors"))
    with pytest.raises(ValueError, match="unknown parameter `itertions`"):
        vservo.train_dynamics(tiny_data, itertions=5, progress=False)
    with pytest.raises(ValueError):
        vservo.Theta([1.0, -1.0], [1, 1, 1, 1])
    # A model-derived FQI start needs the model's data set: a clear error, not theta = 1.
    with pytest.raises(ValueError, match="run_pipeline"):
        vservo.fqi(tiny_model, task=TINY_TASK, progress=False, init="InverseAction")
    with pytest.raises(ValueError, match="run_pipeline"):
        vservo.fqi(tiny_model, task=TINY_TASK, progress=False, fixed_support=True)
    with pytest.raises(ValueError, match="validation_episodes"):
        vservo.fqi(tiny_model, task=TINY_TASK, progress=False, validation_episodes=0)
    with pytest.raises(ValueError):
        vservo.evaluate(tiny_model, vservo.Theta.ones(3), n=1, task=TINY_TASK, progress=False)
    # A panic inside Rust arrives as an exception; the process survives.
    with pytest.raises(vservo.VservoError, match="panic"):
        vservo._core._panic_for_tests()
    assert math.isfinite(vservo.evaluate(tiny_model, None, n=1, task=TINY_TASK,
                                         progress=False).mean)


def test_a_feature_callable_that_raises_surfaces_its_own_exception(tiny_model):
    # The servo reads features; the zero action (theta None) does not call the extractor.
    servo = vservo.Theta.ones(tiny_model.n_cl)

    class Boom:
        kind = "pixels"
        channels = 3

        def __call__(self, images):
            raise RuntimeError("boom from the callable")

    with pytest.raises(RuntimeError, match="boom from the callable"):
        vservo.evaluate(tiny_model, servo, features=Boom(), n=1, task=TINY_TASK, progress=False)

    class WrongShape:
        kind = "pixels"
        channels = 3

        def __call__(self, images):
            return np.zeros((len(images), 3, 16, 16), np.float32)

    with pytest.raises(ValueError, match="32, 32"):
        vservo.evaluate(tiny_model, servo, features=WrongShape(), n=1, task=TINY_TASK,
                        progress=False)


def test_feature_callables_of_any_map_size_make_their_own_pyramid(tiny_data):
    """A callable's maps set the pyramid's base (issue 21): 8x8 by its `map_size`, 16x16 as
    probed on a black frame; a model of one size refuses features of another."""

    class Blocks:
        kind = "test:rgb-blocks-8"
        channels = 3
        map_size = (8, 8)

        def __call__(self, images):
            x = images.astype(np.float32).reshape(len(images), 8, 16, 8, 16, 3)
            return np.ascontiguousarray(x.mean(axis=(2, 4)).transpose(0, 3, 1, 2))

    def probed(images):
        x = images.astype(np.float32).reshape(len(images), 16, 8, 16, 8, 3)
        return np.ascontiguousarray(x.mean(axis=(2, 4)).transpose(0, 3, 1, 2))

    models = {}
    for f, side in ((Blocks(), 8), (probed, 16)):
        data = tiny_data.with_features(f, progress=False)
        assert data.features.shape[-2:] == (side, side)
        m = vservo.train_dynamics(data, iterations=20, progress=False)
        assert m.levels == [(side, side), (side // 2, side // 2), (side // 4, side // 4)]
        servo = vservo.ServoPolicy(m, None, tiny_data.images[0, 0], features=f)
        u = servo.act_image(tiny_data.images[0, 3])
        assert u.shape == (4,) and np.isfinite(u).all()
        models[side] = m
    mislabeled = Blocks()
    mislabeled.kind = models[16].feature_kind
    with pytest.raises(ValueError, match="16x16.*8x8"):
        vservo.ServoPolicy(models[16], None, tiny_data.images[0, 0], features=mislabeled)


def test_no_public_signature_restates_a_rust_default():
    """Numbers that Rust's parameter structs own (tasks in parallel, test episodes, n_f, the
    dynamics variant, iterations...) are None in Python's signatures and the stubs: a caller
    who leaves them out gets ``default_params()``'s values, which Python never copies."""
    import inspect

    from vservo import _core

    funcs = [vservo.generate_dynamics_data, vservo.train_dynamics, vservo.fqi, vservo.cem,
             vservo.evaluate, _core.train_dynamics, _core.fqi, _core.cem, _core.evaluate]
    owned = {"parallel", "n", "n_f", "dynamics", "trajectories", "steps", "seed", "iterations",
             "sampling_iters", "rollouts_per_iter", "fqi_iters"}
    for f in funcs:
        for name, p in inspect.signature(f).parameters.items():
            if name in owned:
                assert p.default is None, f"{f.__qualname__}({name}={p.default!r})"
    # ... and None means the Rust default.
    d = vservo.default_params()["config"]
    assert d["parallel"] >= 1 and d["n_f"] >= 1 and d["dynamics"] in ("locally_connected",
                                                                     "fully_connected")


def test_evaluate_without_n_runs_every_fixed_test_episode(tiny_model):
    r = vservo.evaluate(tiny_model, None, task={"horizon": 2}, progress=False)
    assert len(r.costs) == vservo.default_params()["config"]["n_test"]


def test_a_servo_window_weighs_the_image_centre_and_bad_windows_are_value_errors(tiny_data,
                                                                                tiny_model):
    goal, frame = tiny_data.images[0, 0], tiny_data.images[0, 3]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    plain = vservo.ServoPolicy(tiny_model, theta, goal, servo="paper")
    win = vservo.ServoPolicy(tiny_model, theta, goal, servo={"window": 0.125})
    assert plain.servo["window"] == 0.0 and win.servo == dict(PAPER, window=0.125)
    assert not np.array_equal(plain.act_image(frame), win.act_image(frame))
    assert vservo.ServoPolicy(tiny_model, theta, goal,
                              servo={"window": 0.0}).servo == PAPER  # 0: none
    for bad in (0.005, -1.0, 9.0):
        with pytest.raises(ValueError, match="sigma"):
            vservo.ServoPolicy(tiny_model, theta, goal, servo={"window": bad})
        with pytest.raises(ValueError, match="sigma"):
            vservo.evaluate(tiny_model, theta, n=1, task={"horizon": 2}, progress=False,
                            servo=f"window={bad}")
    with pytest.raises(ValueError, match="sigma"):
        vservo.ServoPolicy(tiny_model, theta, goal, servo="window=nan")
    with pytest.raises(ValueError):  # NaN is not JSON: refused before the spec is read
        vservo.ServoPolicy(tiny_model, theta, goal, servo={"window": float("nan")})
    kw = dict(n=2, task={"horizon": 15}, progress=False)
    a = vservo.evaluate(tiny_model, theta, servo={"window": 0.125}, **kw)
    assert a.costs == vservo.evaluate(tiny_model, theta, servo="window=0.125", **kw).costs
    assert a.costs != vservo.evaluate(tiny_model, theta, servo="paper", **kw).costs


def test_the_feedforward_acts_from_the_second_step_on_and_bad_rates_are_value_errors(tiny_data,
                                                                                     tiny_model):
    frames = tiny_data.images[0, 1:5]
    goal = tiny_data.images[0, 0]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    plain = vservo.ServoPolicy(tiny_model, theta, goal, servo="paper")
    fed = vservo.ServoPolicy(tiny_model, theta, goal, servo={"feedforward": 0.2})
    assert plain.servo["feedforward"] == 0.0 and fed.servo == dict(PAPER, feedforward=0.2)
    # No residual before the first action: the first step is the plain servo's.
    np.testing.assert_array_equal(plain.act_image(frames[0]), fed.act_image(frames[0]))
    later = [(plain.act_image(f), fed.act_image(f)) for f in frames[1:]]
    assert any(not np.array_equal(a, b) for a, b in later)
    # A new goal starts a new episode.
    fed.set_goal(goal)
    np.testing.assert_array_equal(
        fed.act_image(frames[0]),
        vservo.ServoPolicy(tiny_model, theta, goal, servo="paper").act_image(frames[0]))
    assert vservo.ServoPolicy(tiny_model, theta, goal,
                              servo="feedforward=0").servo == PAPER  # 0: none
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="rate"):
            vservo.ServoPolicy(tiny_model, theta, goal, servo={"feedforward": bad})
        with pytest.raises(ValueError, match="rate"):
            vservo.evaluate(tiny_model, theta, n=1, task={"horizon": 2}, progress=False,
                            servo=f"feedforward={bad}")
    with pytest.raises(ValueError):
        vservo.ServoPolicy(tiny_model, theta, goal, servo={"feedforward": float("nan")})
    kw = dict(n=2, task={"horizon": 15}, progress=False)
    a = vservo.evaluate(tiny_model, theta, servo={"feedforward": 0.2}, **kw)
    assert a.costs == vservo.evaluate(tiny_model, theta, servo="feedforward=0.2", **kw).costs
    assert a.costs != vservo.evaluate(tiny_model, theta, servo="paper", **kw).costs


# ------------------------------------------------------------------------------ servo specs


def test_every_form_of_a_servo_spec_gives_the_same_servo(tiny_data, tiny_model):
    """``servo=`` as None (the base config's, the main job's), a str or a dict (short or full
    window and feedforward) is one spec, read by Rust's one parser: the same ``.servo`` dict
    and the same actions step after step (the feedforward carries state); the dict that
    ``.servo`` gives back reads to the same servo again."""
    goal, frames = tiny_data.images[0, 0], tiny_data.images[0, 1:6]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    assert vservo.default_params()["config"]["servo"] == MAIN_JOB
    forms = [None, "mode=clip,window=0.0625,feedforward=0.2", " window=0.0625, feedforward=0.2 ",
             MAIN_JOB, {"window": 0.0625, "feedforward": 0.2},
             {"mode": "clip", "window": {"sigma": 0.0625, "center": [0.5, 0.5]},
              "feedforward": {"rate": 0.2, "gain": 1.0}}]

    def actions(servo):
        return [servo.act_image(f) for f in frames]

    servos = [vservo.ServoPolicy(tiny_model, theta, goal, servo=f) for f in forms]
    assert all(s.servo == MAIN_JOB for s in servos), [s.servo for s in servos]
    want = actions(servos[0])
    for form, s in zip(forms[1:], servos[1:]):
        for a, b in zip(actions(s), want):
            np.testing.assert_array_equal(a, b, err_msg=repr(form))
    back = vservo.ServoPolicy(tiny_model, theta, goal, servo=servos[0].servo)
    assert back.servo == MAIN_JOB
    for a, b in zip(actions(back), want):
        np.testing.assert_array_equal(a, b)
    # The paper's servo: "paper", keys left out, 0 for none.
    for form in ("paper", "", "mode=clip", "window=0,feedforward=0", {}, PAPER,
                 {"window": 0, "feedforward": 0}):
        assert vservo.ServoPolicy(tiny_model, theta, goal, servo=form).servo == PAPER, form
    paper = actions(vservo.ServoPolicy(tiny_model, theta, goal, servo="paper"))
    assert any(not np.array_equal(a, b) for a, b in zip(paper, want)), "the forms prove nothing"
    # A window off the centre and a gain other than 1 come back in full; exact mode too.
    odd = {"mode": "exact", "window": {"sigma": 0.1, "center": [0.5, 0.4]},
           "feedforward": {"rate": 0.3, "gain": 0.5}}
    s = vservo.ServoPolicy(tiny_model, theta, goal, servo=odd)
    assert s.servo == odd
    assert vservo.ServoPolicy(tiny_model, theta, goal, servo=s.servo).servo == odd
    # A window that grows level by level (growth 1 is left out of the written form, as above)
    # reads back to itself and acts unlike the one-sigma window.
    grown = {**odd, "window": {"sigma": 0.1, "center": [0.5, 0.4], "growth": 2.0}}
    g = vservo.ServoPolicy(tiny_model, theta, goal, servo=grown)
    assert g.servo == grown
    assert any(not np.array_equal(a, b) for a, b in zip(actions(g), actions(s)))
    with pytest.raises(ValueError, match="growth"):
        vservo.ServoPolicy(tiny_model, theta, goal,
                           servo={"window": {"sigma": 0.1, "center": [0.5, 0.5], "growth": 0}})
    # The learners and the evaluation read every form alike.
    kw = dict(n=2, task={"horizon": 15}, parallel=2, progress=False)
    costs = [vservo.evaluate(tiny_model, theta, servo=f, **kw).costs for f in forms[:4]]
    assert all(c == costs[0] for c in costs), costs


def test_the_old_box_spelling_is_read_as_exact_with_a_warning(tiny_data, tiny_model):
    goal = tiny_data.images[0, 0]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    for old in ("mode=box,window=0.125", {"mode": "box", "window": 0.125}):
        with pytest.warns(FutureWarning, match='"box" is read as "exact"'):
            s = vservo.ServoPolicy(tiny_model, theta, goal, servo=old)
        assert s.servo["mode"] == "exact", s.servo
    # The new spelling is quiet, and a config's [servo] table reads the old one alike.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vservo.ServoPolicy(tiny_model, theta, goal, servo="mode=exact")
    with pytest.warns(FutureWarning, match='"box" is read as "exact"'):
        with pytest.raises(ValueError, match="stage must be"):  # after the config is read
            vservo._core.prepare_artifacts({"servo": {"mode": "box"}}, stage="none")


def test_bad_servo_specs_are_value_errors_that_say_what_is_wrong(tiny_data, tiny_model):
    goal = tiny_data.images[0, 0]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    cases = [
        ("windw=0.1", 'unknown key "windw"'),
        ({"windw": 0.1, "mode": "clip"}, 'unknown key "windw"'),
        ({"mode": "fast"}, "fast"),
        ({"window": 5.0}, "sigma"),
        ("window=-0.1", "sigma"),
        ({"window": 0.005}, "sigma"),
        ({"window": "wide"}, "sigma"),
        ({"feedforward": 1.5}, "rate"),
        ("feedforward=-0.1", "rate"),
        ({"feedforward": {"rate": 0.2, "gain": 9.0}}, "gain"),
        ("window", "key=value"),
        ("window=0.1,window=0.2", "twice"),
    ]
    for bad, msg in cases:
        with pytest.raises(vservo.InvalidInputError, match=re.escape(msg)) as e:
            vservo.ServoPolicy(tiny_model, theta, goal, servo=bad)
        assert isinstance(e.value, ValueError) and "servo" in str(e.value), str(e.value)
    # Every entry point reads it with the same parser, before any work.
    quick = dict(task={"horizon": 2}, progress=False)
    f = np.zeros((1, 3, 32, 32), np.float32)
    for call in (lambda s: vservo.evaluate(tiny_model, theta, n=1, servo=s, **quick),
                 lambda s: vservo.fqi(tiny_model, servo=s, **quick),
                 lambda s: vservo.cem(tiny_model, servo=s, **quick),
                 lambda s: vservo._core.servo_terms(tiny_model, f, f, s),
                 lambda s: vservo._core.ServoTermsBatch(tiny_model, 1, s)):
        with pytest.raises(vservo.InvalidInputError, match='unknown key "windw"'):
            call("windw=0.1")
        with pytest.raises(TypeError, match="servo must be"):
            call(0.125)
    # Anything but None, a str or a dict is a TypeError.
    for bad in (0.125, 1, ["window=0.1"], ("paper",), b"paper"):
        with pytest.raises(TypeError, match="servo must be None, a str .* or a dict"):
            vservo.ServoPolicy(tiny_model, theta, goal, servo=bad)
    # The loose settings of before are gone; as FQI / CEM keywords they say where they went.
    with pytest.raises(TypeError):
        vservo.ServoPolicy(tiny_model, theta, goal, window=0.125)
    with pytest.raises(TypeError):
        vservo.evaluate(tiny_model, theta, n=1, window=0.125, **quick)
    for kw in ({"mode": "exact"}, {"window": 0.125}, {"feedforward": 0.2}):
        for learn in (vservo.fqi, vservo.cem):
            with pytest.raises(vservo.InvalidInputError, match="servo spec"):
                learn(tiny_model, progress=False, **kw)
    # The stateless terms of one step have no feedforward: the base config's is refused.
    with pytest.raises(vservo.InvalidInputError, match="ServoTermsBatch"):
        vservo._core.servo_terms(tiny_model, f, f)
    zz, _, _ = vservo._core.servo_terms(tiny_model, f, f, {"window": 0.125, "feedforward": 0})
    assert zz.shape == (1, tiny_model.n_cl)


# ----------------------------------------------------------------------- configs and bundles

#: A tiny run as a TOML file, and the same run as a dict: the pipeline reads both onto the
#: base config alike.
TINY_TOML = """
features = "pixels"
methods = ["zero", "unweighted"]
n_test = 2
parallel = 4
strips = 0

[servo]
window = 0.25
feedforward = 0.1

[task]
horizon = 20

[data]
trajectories = 6
steps = 10
seed = 0
parallel = 4

[train]
iterations = 150
seed = 0
"""
TINY_DICT = {
    "features": "pixels",
    "methods": ["zero", "unweighted"],
    "n_test": 2,
    "parallel": 4,
    "strips": 0,
    "servo": {"window": 0.25, "feedforward": 0.1},
    "task": TINY_TASK,
    "data": {k: TINY_DATA[k] for k in ("trajectories", "steps", "seed", "parallel")},
    "train": TINY_TRAIN,
}


def _timeless(x):
    """A results.json without what the clock decides (seconds, rates, dates)."""
    if isinstance(x, dict):
        return {k: _timeless(v) for k, v in x.items()
                if not re.search(r"second|_s$|rate|time|date|wall|created|elapsed", k)}
    if isinstance(x, list):
        return [_timeless(v) for v in x]
    return x


def test_run_pipeline_reads_a_toml_file_as_the_same_dict(pipeline_run, tmp_path):
    out, _ = pipeline_run
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        tomllib = None
    if tomllib is not None:
        assert tomllib.loads(TINY_TOML) == TINY_DICT
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_TOML)
    cache = str(out / "cache")  # the data set and model of the module's run
    by_dict = vservo.run_pipeline(TINY_DICT, out=str(tmp_path / "dict"), cache=cache,
                                  progress=False)
    by_path = vservo.run_pipeline(str(path), out=str(tmp_path / "path"), cache=cache,
                                  progress=False)
    by_pathlike = vservo.run_pipeline(pathlib.Path(path), out=str(tmp_path / "pathlike"),
                                      cache=cache, progress=False)
    assert by_dict["config"] == by_path["config"] == by_pathlike["config"]
    assert by_dict["config"]["servo"] == {"mode": "clip", "window": 0.25, "feedforward": 0.1}
    assert by_dict["config"]["features"] == "pixels"
    assert [m["method"] for m in by_dict["results"]] == ["zero", "unweighted"]
    assert _timeless(by_dict["results"]) == _timeless(by_path["results"])
    assert _timeless(by_path["results"]) == _timeless(by_pathlike["results"])
    # A run directory's config.toml is a config file too: it gives the same run again.
    again = vservo.run_pipeline(str(tmp_path / "path" / "config.toml"),
                                out=str(tmp_path / "again"), cache=cache, progress=False)
    assert again["config"] == by_path["config"]
    assert _timeless(again["results"]) == _timeless(by_path["results"])
    # ... and prepare_artifacts takes the same forms (the artifacts are the cached ones).
    a = vservo.prepare_artifacts(str(path), cache, "model", progress=False)
    b = vservo.prepare_artifacts(TINY_DICT, cache, "model", progress=False)
    assert a == b and a["built"] == []
    with pytest.raises(FileNotFoundError, match="does not exist"):
        vservo.run_pipeline(str(tmp_path / "missing.toml"), out=str(tmp_path / "never"),
                            progress=False)
    bad = tmp_path / "old.toml"
    bad.write_text("servo_window = 0.125\n")
    with pytest.raises(vservo.InvalidInputError, match=r"servo\.window"):
        vservo.run_pipeline(str(bad), out=str(tmp_path / "never"), progress=False)
    with pytest.raises(TypeError, match="config must be"):
        vservo.run_pipeline(3, out=str(tmp_path / "never"), progress=False)
    assert not (tmp_path / "never").exists()


def test_read_servo_bundle_gives_the_served_servo_of_a_run_directory(pipeline_run, tmp_path):
    out, _ = pipeline_run
    run = out / "run"
    b = vservo.read_servo_bundle(str(run))
    assert b["method"] == "fqi" and b["features"] == "pixels" and b["servo"] == PAPER
    assert os.path.isfile(b["model"])
    assert b["theta"] == vservo.Theta.load(str(run / "theta-fqi.json"))
    assert b["fingerprint"] == json.loads((run / "servo.json").read_text())["fingerprint"]
    model = vservo.BilinearDynamics.load(b["model"])
    assert model.feature_kind == "pixels" and model.n_cl == b["theta"].n_cl
    assert vservo._core.read_servo_bundle(run)["model"] == b["model"]  # a PathLike too
    with pytest.raises(vservo.VservoError, match="cem"):
        vservo.read_servo_bundle(str(run), "cem")
    with pytest.raises(vservo.VservoError, match="servo.json"):
        vservo.read_servo_bundle(str(out))
    # A run under a servo of its own serves it: the spec of its [servo].
    cfg = dict(TINY_DICT, methods=["unweighted"])
    vservo.run_pipeline(cfg, out=str(tmp_path / "win"), cache=str(out / "cache"),
                        progress=False)
    w = vservo.read_servo_bundle(str(tmp_path / "win"))
    assert w["method"] == "unweighted" and w["features"] == "pixels"
    assert w["servo"] == {"mode": "clip", "window": 0.25, "feedforward": 0.1}
    assert w["theta"] == vservo.Theta.ones(model.n_cl) and os.path.isfile(w["model"])
    assert os.path.samefile(w["model"], b["model"])  # the one cached model
