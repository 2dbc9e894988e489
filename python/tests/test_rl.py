"""The env with stable-baselines3 (the `rl` extra)."""

import pytest
from conftest import require

sb3 = require("stable_baselines3")

import vservo  # noqa: E402

pytestmark = pytest.mark.torch


def test_ppo_runs_a_few_hundred_steps():
    env = vservo.CarFollowEnv(task={"horizon": 30})
    model = sb3.PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=1,
                    verbose=0, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (4,)
