"""The method from Python: the same numbers as the Rust path, pluggable features, files,
the servo, and errors that are exceptions (never a crash)."""

import json
import math

import numpy as np
import pytest

import vservo
from conftest import TINY_DATA, TINY_FQI, TINY_TASK, TINY_TRAIN


def _config():
    return {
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
    r = vservo.fqi(tiny_model, task=TINY_TASK, parallel=4, progress=False, **TINY_FQI)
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
    ev = vservo.evaluate(tiny_model, r.theta, n=2, task=TINY_TASK, parallel=4, progress=False)
    assert ev.costs == res["results"][0]["train_cars"]["costs"]


def test_a_run_directory_is_a_servo_bundle(pipeline_run, tiny_data):
    out, res = pipeline_run
    run = out / "run"
    bundle = json.loads((run / "servo.json").read_text())
    assert bundle["serve"] == "fqi" and bundle["features"] == "pixels"
    assert bundle["servos"]["fqi"]["theta"] == "theta-fqi.json"
    # The servo loaded from the directory alone is the one built from its parts.
    model = vservo.BilinearDynamics.load(bundle["model"])
    theta = vservo.Theta.load(str(run / "theta-fqi.json"))
    goal, frame = tiny_data.images[1, 0], tiny_data.images[1, 4]
    loaded = vservo.load_servo(str(run), goal)
    assert loaded.theta == theta
    assert np.array_equal(loaded.act_image(frame),
                          vservo.ServoPolicy(model, theta, goal).act_image(frame))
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
    s = vservo.ServoPolicy(tiny_model, theta, goal)
    u_img = s.act_image(frame)
    u_feat = s.act(vservo.pixel_features(frame[None])[0])
    assert u_img.dtype == np.float32 and u_img.shape == (4,)
    assert np.array_equal(u_img, u_feat)
    assert np.all(np.abs(u_img) <= 1.0)
    # The goal itself needs no correction beyond the model's drift term; a different frame
    # gives a different action.
    assert not np.array_equal(s.act_image(goal), u_img)
    # A goal given as features is the same goal.
    s2 = vservo.ServoPolicy(tiny_model, theta, vservo.pixel_features(goal[None])[0])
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
    plain = vservo.ServoPolicy(tiny_model, theta, goal)
    win = vservo.ServoPolicy(tiny_model, theta, goal, window=0.125)
    assert plain.window is None and win.window == 0.125
    assert not np.array_equal(plain.act_image(frame), win.act_image(frame))
    assert vservo.ServoPolicy(tiny_model, theta, goal, window=0.0).window is None  # 0: none
    for bad in (0.005, -1.0, float("nan"), 9.0):
        with pytest.raises(ValueError, match="sigma"):
            vservo.ServoPolicy(tiny_model, theta, goal, window=bad)
        with pytest.raises(ValueError, match="sigma"):
            vservo.evaluate(tiny_model, theta, n=1, task={"horizon": 2}, progress=False,
                            window=bad)
    kw = dict(n=2, task={"horizon": 15}, progress=False)
    a = vservo.evaluate(tiny_model, theta, window=0.125, **kw)
    assert a.costs == vservo.evaluate(tiny_model, theta, window=0.125, **kw).costs
    assert a.costs != vservo.evaluate(tiny_model, theta, **kw).costs


def test_the_feedforward_acts_from_the_second_step_on_and_bad_rates_are_value_errors(tiny_data,
                                                                                     tiny_model):
    frames = tiny_data.images[0, 1:5]
    goal = tiny_data.images[0, 0]
    theta = vservo.Theta.ones(tiny_model.n_cl)
    plain = vservo.ServoPolicy(tiny_model, theta, goal)
    fed = vservo.ServoPolicy(tiny_model, theta, goal, feedforward=0.2)
    assert plain.feedforward is None and fed.feedforward == 0.2
    # No residual before the first action: the first step is the plain servo's.
    np.testing.assert_array_equal(plain.act_image(frames[0]), fed.act_image(frames[0]))
    later = [(plain.act_image(f), fed.act_image(f)) for f in frames[1:]]
    assert any(not np.array_equal(a, b) for a, b in later)
    # A new goal starts a new episode.
    fed.set_goal(goal)
    np.testing.assert_array_equal(fed.act_image(frames[0]),
                                  vservo.ServoPolicy(tiny_model, theta, goal).act_image(frames[0]))
    assert vservo.ServoPolicy(tiny_model, theta, goal, feedforward=0.0).feedforward is None
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="rate"):
            vservo.ServoPolicy(tiny_model, theta, goal, feedforward=bad)
        with pytest.raises(ValueError, match="rate"):
            vservo.evaluate(tiny_model, theta, n=1, task={"horizon": 2}, progress=False,
                            feedforward=bad)
    kw = dict(n=2, task={"horizon": 15}, progress=False)
    a = vservo.evaluate(tiny_model, theta, feedforward=0.2, **kw)
    assert a.costs == vservo.evaluate(tiny_model, theta, feedforward=0.2, **kw).costs
    assert a.costs != vservo.evaluate(tiny_model, theta, **kw).costs
