"""Shared fixtures: a tiny task (short horizon) and a tiny pixel data set and model, built
once per session, so the suite stays within its time budget on 2 cores."""

import os
import pathlib
import tempfile

import pytest

# Mesa's window-system probing complains when this is unset.
if not os.environ.get("XDG_RUNTIME_DIR"):
    d = os.path.join(tempfile.gettempdir(), f"vservo-runtime-{os.getuid()}")
    os.makedirs(d, mode=0o700, exist_ok=True)
    os.environ["XDG_RUNTIME_DIR"] = d

import vservo  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[2]
#: Episodes of 20 steps instead of 100: same task, 5x cheaper rollouts.
TINY_TASK = {"horizon": 20}
TINY_DATA = dict(trajectories=6, steps=10, seed=0, parallel=4)
TINY_TRAIN = dict(iterations=150, seed=0)
TINY_FQI = dict(sampling_iters=1, rollouts_per_iter=2, fqi_iters=2)


@pytest.fixture(scope="session")
def tiny_data():
    return vservo.generate_dynamics_data(task=TINY_TASK, progress=False, **TINY_DATA)


@pytest.fixture(scope="session")
def tiny_model(tiny_data):
    return vservo.train_dynamics(tiny_data, progress=False, **TINY_TRAIN)


@pytest.fixture(scope="session")
def repo():
    return REPO
