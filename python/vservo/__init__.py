"""vservo: learned visual servoing with deep features and fitted Q-iteration (Lee, Levine &
Abbeel, ICLR 2017), a Rust core with Python bindings.

The Rust core (``vservo._core``) does the work; this package re-exports it with keyword
arguments, adds the gymnasium environments (:mod:`vservo.env`) and, with the ``torch`` extra,
the deep feature extractors (:mod:`vservo.features`).

A pixel servo, trained and evaluated from Python::

    import vservo
    data = vservo.generate_dynamics_data(trajectories=20, steps=20)
    model = vservo.train_dynamics(data, iterations=500)
    result = vservo.fqi(model, sampling_iters=1, rollouts_per_iter=4, fqi_iters=2)
    print(vservo.evaluate(model, result.theta, n=10))

Features are pluggable: any callable mapping uint8 images (N, 128, 128, 3) to float32 features
(N, C, H, W) can be passed as ``features=`` to data generation, training, FQI, CEM,
evaluation and the servo (e.g. ``vservo.features.EfficientNetLite0("block3")``). H x W is
32 x 32, or what its ``map_size`` attribute says (probed on one frame when it has no
``channels``): the pyramid starts there (e.g. 4 x 4 for ``block7@native``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

# Mesa's window-system probing (the headless renderer) prints "XDG_RUNTIME_DIR is invalid or
# not set" on stderr when it is unset: give it a private directory, as a desktop session would.
if not os.environ.get("XDG_RUNTIME_DIR"):
    _uid = os.getuid() if hasattr(os, "getuid") else 0
    _runtime_dir = os.path.join("/tmp", f"vservo-runtime-{_uid}")
    try:
        os.makedirs(_runtime_dir, mode=0o700, exist_ok=True)
        os.environ["XDG_RUNTIME_DIR"] = _runtime_dir
    except OSError:
        pass

from . import _core  # noqa: E402
from ._core import (
    BilinearDynamics,
    DynamicsDataset,
    ServoPolicy,
    Standardizer,
    Theta,
    VecTask,
    car_model_names,
    default_params,
)
from .env import CarFollowEnv, CarFollowVecEnv, register
from .errors import (
    FileFormatError,
    InvalidInputError,
    VservoError,
    VservoFileNotFoundError,
    VservoIOError,
)
from .pixels import PixelFeatures, pixel_features

__version__: str = _core.__version__

#: A feature callable: uint8 images (N, H, W, 3) -> float32 features (N, C, h, w), (h, w) its
#: ``map_size`` (32 x 32 by default).
FeatureFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class LearnResult:
    """What :func:`fqi` or :func:`cem` learned: the best validated theta, its validation cost,
    which evaluation it came from, and the per-iteration history (validation cost, samples,
    theta ...) as dicts."""

    theta: Theta
    best_validation_cost: float
    best_index: int
    history: List[Dict[str, Any]] = field(default_factory=list)
    scoring_rollouts: Optional[int] = None


@dataclass
class EvalResult:
    """Mean +- standard error of trajectory cost over the episodes, and each episode's cost."""

    mean: float
    stderr: float
    costs: List[float]

    def __str__(self) -> str:
        return f"{self.mean:.2f} ± {self.stderr:.2f} ({len(self.costs)} trajectories)"


def _given(**kw: Any) -> Dict[str, Any]:
    """The keywords a caller gave (not None): the rest keep the Rust parameter structs'
    defaults (``default_params()`` lists them), which Python never restates."""
    return {k: v for k, v in kw.items() if v is not None}


def generate_dynamics_data(trajectories: Optional[int] = None, steps: Optional[int] = None,
                           cars: Optional[str] = None, seed: Optional[int] = None,
                           parallel: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
                           features: Optional[FeatureFn] = None, progress: bool = True,
                           **data: Any) -> DynamicsDataset:
    """Roll out the data policy (SPEC 1, paper appendix C) and return the dynamics data set:
    ``trajectories`` full trajectories (default DataParams': 100) of ``steps`` steps (100)
    around ``cars`` ("train"/"novel"). With ``features``, the raw features of every frame are
    stored too. ``task`` overrides task parameters (e.g. ``{"car_speed": 2.5}``); other
    keywords override DataParams (e.g. ``policy={"avoid_occlusion": False}``)."""
    data = dict(data, **_given(trajectories=trajectories, steps=steps, cars=cars, seed=seed,
                               parallel=parallel))
    return _core.generate_dynamics_data(task, data or None, features, progress)


def train_dynamics(dataset: DynamicsDataset, iterations: Optional[int] = None,
                   dynamics: Optional[str] = None, n_f: Optional[int] = None,
                   seed: Optional[int] = None, features: Optional[FeatureFn] = None,
                   progress: bool = True, **params: Any) -> BilinearDynamics:
    """Train the bilinear feature dynamics (SPEC 3) with Adam on ``dataset``'s features (or
    ``features`` computed first, or pixel features). ``iterations``, ``seed`` and the other
    keywords override TrainParams (``batch_size``, ``learning_rate``, ``val_fraction``,
    ``levels``, ...; defaults: ``default_params()["train"]``). ``dynamics``
    ("locally_connected" / "fully_connected") and ``n_f`` default to the run config's
    (``default_params()["config"]``). The returned model's ``report`` holds the training
    and validation losses."""
    params = dict(params, **_given(iterations=iterations, seed=seed))
    return _core.train_dynamics(dataset, dynamics, n_f, features, progress, params)


def _learn(d: Dict[str, Any]) -> LearnResult:
    return LearnResult(theta=d["best_theta"], best_validation_cost=d["best_validation_cost"],
                       best_index=d["best_index"], history=d["history"],
                       scoring_rollouts=d.get("scoring_rollouts"))


def fqi(model: BilinearDynamics, features: Optional[FeatureFn] = None,
        sampling_iters: Optional[int] = None, rollouts_per_iter: Optional[int] = None,
        fqi_iters: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
        parallel: Optional[int] = None, progress: bool = True, window: Optional[float] = None,
        feedforward: Optional[float] = None, **params: Any) -> LearnResult:
    """Fitted Q-iteration for theta (SPEC 5, Algorithm 1) with the project's fixed seeds: S
    sampling iterations of noisy rollouts, K FQI iterations each, validation before each and
    after the last; the best validated theta wins. These and the other keywords override
    FqiParams (``gamma``, ``nu``, ``noise_std``, ``mode``, ``noise_seed``, ``n_step``, ...;
    defaults, the paper's: ``default_params()["fqi"]``). ``window``: the servo's spatial
    window, its std in fractions of the image width, centred on the image (None or 0: none, the
    paper's servo; here and in :func:`cem`, :func:`evaluate`, :class:`ServoPolicy`).
    ``feedforward``: the rate of the servo's exponential mean of its prediction residuals,
    which it expects again (the target's own motion; None or 0: none, the paper's servo;
    likewise in those)."""
    params = dict(params, **_given(sampling_iters=sampling_iters,
                                   rollouts_per_iter=rollouts_per_iter, fqi_iters=fqi_iters))
    return _learn(_core.fqi(model, features, task, parallel, progress, params, window,
                            feedforward))


def cem(model: BilinearDynamics, features: Optional[FeatureFn] = None, space: str = "unweighted",
        iterations: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
        parallel: Optional[int] = None, progress: bool = True, window: Optional[float] = None,
        feedforward: Optional[float] = None, **params: Any) -> LearnResult:
    """The cross-entropy method on theta (SPEC 6): ``space`` "unweighted" (one shared feature
    weight and lambda) or "full". ``iterations`` and the other keywords override CemParams
    (``population_factor``, ``elite_frac``, ``rollouts_per_candidate``, ``seed``, ...;
    defaults: ``default_params()["cem"]``); ``window`` and ``feedforward`` as in :func:`fqi`."""
    params = dict(params, **_given(iterations=iterations))
    return _learn(_core.cem(model, features, space, task, parallel, progress, params, window,
                            feedforward))


def evaluate(model: BilinearDynamics, theta: Optional[Theta] = None,
             features: Optional[FeatureFn] = None, car_set: str = "train",
             n: Optional[int] = None,
             seeds: Optional[Sequence[int]] = None, mode: str = "clip",
             task: Optional[Dict[str, Any]] = None, parallel: Optional[int] = None,
             progress: bool = True, window: Optional[float] = None,
             feedforward: Optional[float] = None) -> EvalResult:
    """Test cost of the servo with ``theta`` (None: the zero action) on the first ``n`` (None:
    all) of the fixed test episodes of ``car_set`` (SPEC 7), or on the episodes of ``seeds``.
    ``parallel`` (here and in :func:`fqi` / :func:`cem`): tasks stepped together, None for
    the run config's (``default_params()["config"]["parallel"]``); ``window`` and
    ``feedforward`` as in :func:`fqi`."""
    d = _core.evaluate(model, theta, features, car_set, n,
                       None if seeds is None else [int(s) for s in seeds], mode, task, parallel,
                       progress, window, feedforward)
    return EvalResult(mean=d["mean"], stderr=d["stderr"], costs=d["costs"])


def run_pipeline(config: Optional[Dict[str, Any]] = None, out: str = "runs/python",
                 cache: str = "runs/cache", features: Optional[FeatureFn] = None,
                 progress: bool = True, threads: Optional[int] = None) -> Dict[str, Any]:
    """The whole ``fqi`` pipeline (what ``cargo run --release --bin fqi`` runs) for ``config``
    (RunConfig overrides, the shape of a run directory's config.toml: ``{"methods": ["fqi"],
    "n_test": 10, "train": {"iterations": 500}, ...}``). Writes the run directory ``out``;
    returns the content of its results.json. ``threads`` sizes the Rust thread pool (default:
    all cores)."""
    return _core.run_pipeline(config, out, cache, features, progress, threads)


def load_servo(run_dir: str, goal: Any, method: Optional[str] = None,
               features: Optional[FeatureFn] = None) -> ServoPolicy:
    """The servo an ``fqi`` run directory recorded (its ``servo.json``: the model file, each
    method's theta and box mode), with goal ``goal`` (an image or raw features, as for
    :class:`ServoPolicy`). ``method``: which of the run's servos (default: the one the bundle
    serves, FQI when it ran); ``features``: the feature callable for images (deep-feature
    models need one)."""
    return _core.load_servo(run_dir, goal, method, features)


def diagnose(run_dir: str) -> Dict[str, Any]:
    """Why FQI learned what it did, from a finished ``fqi`` run directory (what ``fqi diagnose
    RUN_DIR`` prints): ``rows``, one per sampling iteration (``validation`` cost of the theta
    it started from, ``chosen``, and ``diagnostics``: the Bellman error split into failure and
    other transitions, the action-dependent share of Q's variance, the Monte-Carlo
    correlation of Q's action-dependent part with the observed returns, ``alpha``, ``b``),
    ``table`` (markdown) and ``plot`` (``RUN_DIR/fqi-diagnostics.png``, validation cost per
    iteration with the chosen theta marked)."""
    return _core.diagnose(run_dir)


def prepare_artifacts(config: Optional[Dict[str, Any]] = None, cache: str = "runs/cache",
                      stage: str = "model", progress: bool = True,
                      threads: Optional[int] = None) -> Dict[str, Any]:
    """Build ``config``'s cached artifacts up to ``stage`` ("data", "features", "model"),
    reusing what the cache holds; returns their paths and ``built`` (what this call made)."""
    return _core.prepare_artifacts(config, cache, stage, progress, threads)


def run_classical(config: Optional[Dict[str, Any]] = None, out: str = "runs/classical",
                  progress: bool = True, threads: Optional[int] = None) -> Dict[str, Any]:
    """The classical IBVS/PBVS baselines on ground truth (what ``baselines classical`` runs):
    for each variant, the gain with the lowest mean cost on the 10 validation trajectories,
    then the first ``n_test`` test trajectories with train and with novel cars.

    ``config`` overrides ClassicalConfig's defaults (every variant, gains 0.05..2.0 step 0.05,
    ``n_test`` 100), e.g. ``{"variants": ["pbvs-next-pose"], "gains": "0.1:2.0:0.1",
    "n_test": 20, "task": {"car_speed": 2.5}}``; ``gains`` is a list or a "lo:hi:step" string.
    Variants: zero, ibvs-bbox, ibvs-next-bbox, pbvs-pose, pbvs-pose-no-rotation,
    pbvs-next-pose, pbvs-next-pose-no-rotation. An unknown key or a bad value raises
    :class:`InvalidInputError` before ``out`` is created. Writes ``out/results.json`` and
    ``out/results.md`` (the table); returns results.json's content (``config``, ``rows``: per
    variant its ``gain``, gain ``search``, ``train_cars`` and ``novel_cars`` costs, ...).
    ``threads`` sizes the Rust thread pool (default: all cores); Ctrl-C stops the run."""
    return _core.run_classical(config, out, progress, threads)


register()

__all__ = [
    "BilinearDynamics",
    "CarFollowEnv",
    "CarFollowVecEnv",
    "DynamicsDataset",
    "EvalResult",
    "FeatureFn",
    "FileFormatError",
    "InvalidInputError",
    "LearnResult",
    "PixelFeatures",
    "ServoPolicy",
    "Standardizer",
    "Theta",
    "VecTask",
    "VservoError",
    "VservoFileNotFoundError",
    "VservoIOError",
    "car_model_names",
    "cem",
    "default_params",
    "diagnose",
    "evaluate",
    "fqi",
    "generate_dynamics_data",
    "load_servo",
    "pixel_features",
    "prepare_artifacts",
    "register",
    "run_classical",
    "run_pipeline",
    "train_dynamics",
]
