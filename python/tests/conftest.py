"""Shared fixtures: a tiny task (short horizon) and a tiny pixel data set and model, built
once per session, so the suite stays within its time budget on 2 cores.

Markers (tiers): `torch` (needs the torch extra, or SB3 on torch), `ray` (needs Ray),
`slow` (over ~20 s on 2 cores). The README's test command runs every tier its venv holds;
e.g. `pytest -m "not slow"` is the quick tier, `pytest -m "not torch and not ray"` needs only
the wheel and numpy/gymnasium. Modules of a tier whose dependency is missing are skipped,
unless VSERVO_REQUIRE_PYTHON=1 (the test command), where a missing dependency is a failure,
except for the tiers named in VSERVO_SKIP_TIERS (comma-separated: the test command names
`torch` when the machine's disk could not hold it; those modules are reported as skipped)."""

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

TIERS = {
    "torch": "needs torch (the `torch` extra; SB3 for the `rl` extra)",
    "ray": "needs Ray (the `ray` extra)",
    "slow": "takes over ~20 s on 2 cores",
}


def pytest_configure(config):
    for name, why in TIERS.items():
        config.addinivalue_line("markers", f"{name}: {why}")


#: The tier of each optional dependency a test module requires (others: no tier).
MODULE_TIERS = {
    "torch": "torch",
    "torchvision": "torch",
    "stable_baselines3": "torch",
    "sb3_contrib": "torch",
    "ray": "ray",
}


def require(module: str):
    """Import `module` for a test module: skip the module when it is missing, except under
    VSERVO_REQUIRE_PYTHON=1 (the README's test command), where that is an error unless the
    module's tier is in VSERVO_SKIP_TIERS (the venv was set up without it, on purpose)."""
    skipped = {t for t in os.environ.get("VSERVO_SKIP_TIERS", "").split(",") if t}
    tier = MODULE_TIERS.get(module)
    if os.environ.get("VSERVO_REQUIRE_PYTHON") == "1" and tier not in skipped:
        import importlib

        return importlib.import_module(module)
    extra = f" (the `{tier}` tier)" if tier else ""
    return pytest.importorskip(module, reason=f"{module} is not installed{extra}")


class ZeroPolicy:
    """The zero action for every episode of a batch (vservo.baselines.episodes' protocol)."""

    def act(self, step):
        import numpy as np

        return np.zeros((step.n, 4), np.float32)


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
