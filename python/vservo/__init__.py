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

The servo spec
--------------

How a servo acts besides its model and theta (its box mode, its spatial window and the
feedforward of its prediction residual) is one value, the *servo spec*, which every entry
point takes as ``servo=`` (:class:`ServoPolicy`, :func:`fqi`, :func:`cem`, :func:`evaluate`,
``vservo._core.servo_terms`` / ``ServoTermsBatch``, the TRPO baseline) and which a run
config holds as its ``[servo]`` table. One parser (Rust's) reads all of its forms:

* ``None``: the base config's servo, the main job's
  (``default_params()["config"]["servo"]``: ``{"mode": "clip", "window": 0.0625,
  "feedforward": 0.2}``);
* a str: ``"mode=clip,window=0.125,feedforward=0.2"`` (keys optional, a key left out is the
  paper's), or ``"paper"``: the paper's servo, ``{"mode": "clip", "window": 0,
  "feedforward": 0}``;
* a dict with the keys ``"mode"``, ``"window"``, ``"feedforward"`` (each optional, likewise).

``mode``: ``"clip"`` (the unconstrained minimiser clipped to the box [-1, 1]^4, the
paper's) or ``"exact"`` (the exact minimiser over the box; the old spelling ``"box"``
reads as ``"exact"``, with a FutureWarning).
``window``: the std of a spatial window centred on the image, in fractions of the image
width (0: none, every position weighs 1), or ``{"sigma": S, "center": [x, y], "growth": g}``
(level l, 0 the finest, has std S * g**l; g = 1 if left out).
``feedforward``: the rate of the servo's exponential mean of its prediction residuals,
which it expects again (the target's own motion; gain 1; 0: none), or
``{"rate": R, "gain": G}``. An unknown key or a bad value raises ValueError
(:class:`InvalidInputError`) naming it; anything but None, a str or a dict raises TypeError.
:attr:`ServoPolicy.servo` gives a servo's spec back as a dict (0.0 for none), which reads
back to the same servo.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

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

#: A servo spec: a str (``"mode=clip,window=0.125,feedforward=0.2"``, ``"paper"``) or a dict
#: (``{"mode": "clip", "window": 0.125, "feedforward": 0.2}``); ``servo=None`` is the base
#: config's. See "The servo spec" in the module docs.
ServoSpec = Union[str, Dict[str, Any]]

#: A run config: RunConfig overrides (a dict, the shape of a run directory's config.toml) or
#: the path of a TOML config file (``"configs/paper.toml"``), each over the base config.
RunConfigLike = Union[Dict[str, Any], str, "os.PathLike[str]"]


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
    ``trajectories`` full trajectories of ``steps`` steps (defaults:
    ``default_params()["data"]``) around ``cars`` ("train"/"novel"). With ``features``, the
    raw features of every frame are stored too. ``task`` overrides task parameters (e.g.
    ``{"car_speed": 2.5}``); other keywords override DataParams (e.g.
    ``policy={"avoid_occlusion": False}``)."""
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


def _no_servo_keys(fn: str, params: Dict[str, Any]) -> None:
    """The servo's settings are ``servo=``'s now, not keywords of the parameter structs: say
    so rather than "unknown parameter"."""
    moved = sorted(k for k in ("mode", "window", "feedforward") if k in params)
    if moved:
        keys = ", ".join(f'"{k}": {params[k]!r}' for k in moved)
        raise InvalidInputError(f"{fn}: {', '.join(moved)} belong to the servo spec now: "
                                f"servo={{{keys}}} (see vservo's \"The servo spec\")")


def _learn(d: Dict[str, Any]) -> LearnResult:
    return LearnResult(theta=d["best_theta"], best_validation_cost=d["best_validation_cost"],
                       best_index=d["best_index"], history=d["history"],
                       scoring_rollouts=d.get("scoring_rollouts"))


def fqi(model: BilinearDynamics, features: Optional[FeatureFn] = None,
        sampling_iters: Optional[int] = None, rollouts_per_iter: Optional[int] = None,
        fqi_iters: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
        parallel: Optional[int] = None, progress: bool = True,
        servo: Optional[ServoSpec] = None, **params: Any) -> LearnResult:
    """Fitted Q-iteration for theta (SPEC 5, Algorithm 1) with the project's fixed seeds: S
    sampling iterations of noisy rollouts, K FQI iterations each, validation before each and
    after the last; the best validated theta wins. These and the other keywords override
    FqiParams (``gamma``, ``nu``, ``noise_std``, ``noise_seed``, ``n_step``, ...; defaults,
    the paper's: ``default_params()["fqi"]``). ``servo``: the servo spec every rollout,
    validation and the result fly (its box mode too; None: the base config's, see "The servo
    spec" in the module docs; here and in :func:`cem`, :func:`evaluate`)."""
    _no_servo_keys("fqi", params)
    params = dict(params, **_given(sampling_iters=sampling_iters,
                                   rollouts_per_iter=rollouts_per_iter, fqi_iters=fqi_iters))
    return _learn(_core.fqi(model, features, task, parallel, progress, params, servo))


def cem(model: BilinearDynamics, features: Optional[FeatureFn] = None, space: str = "unweighted",
        iterations: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
        parallel: Optional[int] = None, progress: bool = True,
        servo: Optional[ServoSpec] = None, **params: Any) -> LearnResult:
    """The cross-entropy method on theta (SPEC 6): ``space`` "unweighted" (one shared feature
    weight and lambda) or "full". ``iterations`` and the other keywords override CemParams
    (``population_factor``, ``elite_frac``, ``rollouts_per_candidate``, ``seed``, ...;
    defaults: ``default_params()["cem"]``); ``servo`` as in :func:`fqi`."""
    _no_servo_keys("cem", params)
    params = dict(params, **_given(iterations=iterations))
    return _learn(_core.cem(model, features, space, task, parallel, progress, params, servo))


def imitate(model: BilinearDynamics, features: Optional[FeatureFn] = None,
            rounds: Optional[int] = None, rollouts_per_round: Optional[int] = None,
            reg: Optional[float] = None, teacher: Optional[str] = None,
            task: Optional[Dict[str, Any]] = None, parallel: Optional[int] = None,
            progress: bool = True, servo: Optional[ServoSpec] = None,
            **params: Any) -> Dict[str, Any]:
    """Imitation of a ground-truth teacher (issue 35): DAgger rounds in which ``teacher``
    (a classical baseline id, default "ibvs-bbox" at ``teacher_gain`` 1.30) labels the states
    the servo visits, and theta is fitted by inverse optimal control (the teacher's action
    makes the servo's gradient vanish: a nonnegative least squares with mean(w) = 1,
    regularized by ``reg`` toward theta = 1). These and the other keywords override the
    ``[imitate]`` table (``first``, ``passes``, ``aggregate``, ``validation_episodes``,
    ``residual_episodes``). Returns a dict: ``best_theta`` (a Theta), ``result`` (rounds,
    validations, trajectories) and ``held_out`` (the residual on train and novel cars)."""
    _no_servo_keys("imitate", params)
    params = dict(params, **_given(rounds=rounds, rollouts_per_round=rollouts_per_round,
                                   reg=reg, teacher=teacher))
    return _core.imitate(model, features, task, parallel, progress, params, servo)


def lambda_search(model: BilinearDynamics, features: Optional[FeatureFn] = None,
                  episodes: Optional[int] = None, budget: Optional[int] = None,
                  task: Optional[Dict[str, Any]] = None, parallel: Optional[int] = None,
                  progress: bool = True, servo: Optional[ServoSpec] = None,
                  **params: Any) -> Dict[str, Any]:
    """The servo's action weights lambda learned by a coordinate search in log space (issue
    35; method ``lambda-search``): from theta = 1, each lambda_j is multiplied or divided by
    ``factor`` (10) while that lowers the ``score`` ("median", or "mean") of the servo flown
    noise-free on the first ``episodes`` (8) validation episodes, until the next candidate
    would pass ``budget`` (100) trajectories, the start's included. These and ``factor`` /
    ``score`` override the ``[lambda_search]`` table. Returns a dict: ``best_theta`` (a
    Theta: w = 1 and the learned lambda), ``best_score``, ``steps`` (every candidate flown:
    lambda, validation, score, trajectories, accepted) and ``trajectories`` (all flown)."""
    _no_servo_keys("lambda_search", params)
    params = dict(params, **_given(episodes=episodes, budget=budget))
    return _core.lambda_search(model, features, task, parallel, progress, params, servo)


def evaluate(model: BilinearDynamics, theta: Optional[Theta] = None,
             features: Optional[FeatureFn] = None, car_set: str = "train",
             n: Optional[int] = None, seeds: Optional[Sequence[int]] = None,
             task: Optional[Dict[str, Any]] = None, parallel: Optional[int] = None,
             progress: bool = True, servo: Optional[ServoSpec] = None) -> EvalResult:
    """Test cost of the servo with ``theta`` (None: the zero action) on the first ``n`` (None:
    all) of the fixed test episodes of ``car_set`` (SPEC 7), or on the episodes of ``seeds``.
    ``parallel`` (here and in :func:`fqi` / :func:`cem`): tasks stepped together, None for
    the run config's (``default_params()["config"]["parallel"]``); ``servo``: the servo
    spec, as in :func:`fqi`."""
    d = _core.evaluate(model, theta, features, car_set, n,
                       None if seeds is None else [int(s) for s in seeds], task, parallel,
                       progress, servo)
    return EvalResult(mean=d["mean"], stderr=d["stderr"], costs=d["costs"])


def run_pipeline(config: Optional[RunConfigLike] = None, out: str = "runs/python",
                 cache: str = "runs/cache", features: Optional[FeatureFn] = None,
                 progress: bool = True, threads: Optional[int] = None) -> Dict[str, Any]:
    """The whole ``fqi`` pipeline (what ``cargo run --release --bin fqi`` runs) for ``config``
    over the base config (the main job's, ``default_params()["config"]``): None for the base
    itself, a dict of RunConfig overrides (the shape of a run directory's config.toml:
    ``{"features": "pixels", "methods": ["fqi"], "n_test": 10, "train": {"iterations": 500},
    "servo": {"window": 0}, ...}``), or the path of a TOML config file (``"configs/paper.toml"``,
    a run's ``config.toml``), read as ``fqi --config FILE`` reads it. Writes the run
    directory ``out``; returns the content of its results.json. ``threads`` sizes the Rust
    thread pool (default: all cores)."""
    return _core.run_pipeline(config, out, cache, features, progress, threads)


def load_servo(run_dir: str, goal: Any, method: Optional[str] = None,
               features: Optional[FeatureFn] = None) -> ServoPolicy:
    """The servo an ``fqi`` run directory recorded (its ``servo.json``: the model file, each
    method's theta and servo spec, which :func:`read_servo_bundle` returns), with goal
    ``goal`` (an image or raw features, as for :class:`ServoPolicy`). ``method``: which of
    the run's servos (default: the one the bundle serves: the action-weight search, else FQI, when run); ``features``: the
    feature callable for images (deep-feature models need one)."""
    return _core.load_servo(run_dir, goal, method, features)


def read_servo_bundle(run_dir: str, method: Optional[str] = None) -> Dict[str, Any]:
    """What an ``fqi`` run directory's ``servo.json`` records of one servo (``method``;
    default: the one the bundle serves), checked as :func:`load_servo` checks it: a dict
    ``{"model": the model file's path, "features", "fingerprint", "method", "servo": its spec
    (the dict form of ``servo=``), "theta": its Theta}``."""
    return _core.read_servo_bundle(run_dir, method)


def diagnose(run_dir: str) -> Dict[str, Any]:
    """Why FQI learned what it did, from a finished ``fqi`` run directory (what ``fqi diagnose
    RUN_DIR`` prints): ``rows``, one per sampling iteration (``validation`` cost of the theta
    it started from, ``chosen``, and ``diagnostics``: the Bellman error split into failure and
    other transitions, the action-dependent share of Q's variance, the Monte-Carlo
    correlation of Q's action-dependent part with the observed returns, ``alpha``, ``b``),
    ``table`` (markdown) and ``plot`` (``RUN_DIR/fqi-diagnostics.png``, validation cost per
    iteration with the chosen theta marked)."""
    return _core.diagnose(run_dir)


def prepare_artifacts(config: Optional[RunConfigLike] = None, cache: str = "runs/cache",
                      stage: str = "model", progress: bool = True,
                      threads: Optional[int] = None) -> Dict[str, Any]:
    """Build ``config``'s cached artifacts (``config`` as in :func:`run_pipeline`: None, a
    dict of overrides or a TOML file's path) up to ``stage`` ("data", "features", "model"),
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


def stress(run_dir: str, n_test: int = 100, conditions: Optional[List[str]] = None,
           ibvs_gain: float = 1.30, progress: bool = True,
           threads: Optional[int] = None) -> Dict[str, Any]:
    """The stress suite of a finished ``fqi`` run directory (what ``fqi stress RUN_DIR``
    runs): on each stress condition (:func:`stress_conditions`; ``conditions``: their names,
    None: all) and car set, on the first ``n_test`` test episodes, the run's served servo,
    the paper's servo on its model, the zero action and ground-truth-box IBVS at
    ``ibvs_gain``. Cells of an existing ``RUN_DIR/stress.json`` flown on the same ``n_test``
    (and gain) are kept; only missing ones fly. Writes ``RUN_DIR/stress.md`` and
    ``stress.json``; returns the report (``conditions``, ``methods``, ``cells``: per
    condition, car set and method ``cost`` {mean, stderr, costs}, ``kept``, the share of
    episodes that keep the car to the horizon, ``steps_to_loss``). A bad condition name or
    ``n_test`` raises :class:`InvalidInputError` naming the valid ones; a directory that is
    no run raises :class:`VservoFileNotFoundError`. OpenCV-tracker IBVS joins the same
    report through ``python -m vservo.baselines stress``."""
    return _core.stress(run_dir, n_test, conditions, ibvs_gain, progress, threads)


def stress_conditions(run_dir: Optional[str] = None) -> List[Tuple[str, str, Dict[str, Any]]]:
    """The stress conditions in report order, each ``(name, what, task)``: ``task`` is the
    run's task (``run_dir``'s config.toml; None: the default task) with the condition's one
    change applied, a dict :class:`VecTask` takes. Defined once, in Rust
    (``vs_experiment::stress::conditions``)."""
    return _core.stress_conditions(run_dir)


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
    "RunConfigLike",
    "ServoPolicy",
    "ServoSpec",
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
    "imitate",
    "lambda_search",
    "load_servo",
    "pixel_features",
    "prepare_artifacts",
    "read_servo_bundle",
    "register",
    "run_classical",
    "run_pipeline",
    "stress",
    "stress_conditions",
    "train_dynamics",
]
