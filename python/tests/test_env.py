"""The gymnasium environments: checker, spaces, seeding, vector env vs single envs."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vservo


def test_check_env_passes_without_warnings():
    env = gym.make("vservo/CarFollow-v0", render_mode="rgb_array", task={"horizon": 10})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_reset_and_step_shapes_dtypes_and_info():
    env = vservo.CarFollowEnv(task={"horizon": 5})
    obs, info = env.reset(seed=3)
    assert set(obs) == {"image", "goal"}
    for k in ("image", "goal"):
        assert obs[k].shape == (128, 128, 3) and obs[k].dtype == np.uint8
    # The first image is the goal image.
    assert np.array_equal(obs["image"], obs["goal"])
    assert info["t"] == 0 and info["car_set"] == "train"
    assert abs(info["car_in_camera"][2] - 30.0) < 0.5  # 30 m ahead on the optical axis
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        total += r
        steps += 1
        assert isinstance(r, float) and r <= 0 and r == -info["cost"]
        assert obs["image"].shape == (128, 128, 3)
        assert info["bbox"].shape == (4,)
        if term or trunc:
            break
    assert steps <= 5
    assert trunc == (info["termination"] == "horizon")
    assert term == (info["termination"] in ("too_close", "out_of_view"))
    assert np.array_equal(env.render(), obs["image"])


def test_same_seed_same_observations_different_seed_different():
    a, b = vservo.CarFollowEnv(), vservo.CarFollowEnv()
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    assert np.array_equal(oa["image"], ob["image"])
    act = np.array([0.3, -0.2, 0.1, 0.2], np.float32)
    for _ in range(3):
        oa = a.step(act)[0]
        ob = b.step(act)[0]
        assert np.array_equal(oa["image"], ob["image"])
    oc, _ = b.reset(seed=12)
    od, _ = a.reset(seed=11)
    assert not np.array_equal(oc["image"], od["image"])
    # Without a seed, resets continue the seeded stream (gymnasium's rules).
    a.reset(seed=5)
    x1 = a.reset()[0]["image"]
    b.reset(seed=5)
    x2 = b.reset()[0]["image"]
    assert np.array_equal(x1, x2)


def test_car_set_and_speed_options():
    env = vservo.CarFollowEnv(car_set="novel", car_speed=2.5)
    _, info = env.reset(seed=1)
    novel = {n for n, s in vservo.car_model_names() if s == "novel"}
    assert info["car_model"] in novel and info["car_set"] == "novel"
    assert env._task.params["car_speed"] == 2.5
    _, info = env.reset(seed=1, options={"car_set": "train"})
    assert info["car_set"] == "train"
    with pytest.raises(ValueError):
        vservo.CarFollowEnv(car_set="bus")


def test_vector_env_matches_single_envs():
    n, steps = 3, 25
    task = {"horizon": 20}
    venv = vservo.CarFollowVecEnv(n, task=task)
    singles = [vservo.CarFollowEnv(task=task) for _ in range(n)]
    vobs, _ = venv.reset(seed=100)
    sobs = [e.reset(seed=100 + i)[0] for i, e in enumerate(singles)]
    for i in range(n):
        assert np.array_equal(vobs["image"][i], sobs[i]["image"])
    rng = np.random.default_rng(0)
    pending = [False] * n
    ended = 0
    for _ in range(steps):
        acts = rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32)
        vobs, vr, vterm, vtrunc, vinfo = venv.step(acts)
        for i, e in enumerate(singles):
            if pending[i]:  # next-step autoreset: this step reset sub-env i
                o, _ = e.reset()
                r, term, trunc = 0.0, False, False
                pending[i] = False
            else:
                o, r, term, trunc, _ = e.step(acts[i])
                pending[i] = term or trunc
                ended += int(term or trunc)
            assert np.array_equal(vobs["image"][i], o["image"]), f"env {i}"
            assert vr[i] == pytest.approx(r, abs=1e-6)
            assert (vterm[i], vtrunc[i]) == (term, trunc)
    assert ended >= 1, "some episode must end (and autoreset) within 25 steps of a 20-step task"


def test_make_vec_uses_the_rust_vector_env():
    envs = gym.make_vec("vservo/CarFollow-v0", num_envs=2, vectorization_mode="vector_entry_point")
    obs, info = envs.reset(seed=0)
    assert obs["image"].shape == (2, 128, 128, 3)
    obs, r, term, trunc, info = envs.step(np.zeros((2, 4), np.float32))
    assert r.shape == (2,) and info["car_in_camera"].shape == (2, 3)
