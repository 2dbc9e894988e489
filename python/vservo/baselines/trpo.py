"""TRPO baselines (SPEC 6; paper section 6 and appendix): sb3-contrib's TRPO over the
car-following task, batched in Rust.

Variants (:data:`VARIANTS`):

* ``servo``: TRPO on the servo's weights. The policy mean is the servo itself
  (:func:`vservo.baselines.servo_torch.servo_action`) with sqrt-parametrized w and lambda
  (w = a^2, lambda = b^2, a = b = 1 at the start: theta = 1), the standard deviation fixed at
  0.2; the baseline (critic) is the paper's CNN on the standardized features of the current
  and goal images. The Rust core computes the servo's terms of each observation once
  (features, pyramid, Jacobian); torch differentiates the 4x4 solve.
* ``position``: end to end on the ground-truth car position (camera frame, now and at the
  goal, / 30 m), MLP 2 x 32, tanh.
* ``pixels``: end to end on raw pixels: the current and goal images stacked (6 channels),
  the paper's CNN (2 conv of 16 4x4 stride-2 filters, fc 32, 32, ReLU).
* ``features``: end to end on deep features (EfficientNet-Lite0 block3 by default) of the
  current and goal images, standardized, with the same CNN.

End-to-end policies learn their standard deviation, initialised to 1 (the paper's); the
critic has the policy's architecture and shares nothing with it. Hyperparameters (one place,
:class:`TrpoConfig`): 4,000 samples per iteration, step size (KL bound) 0.01, discount 0.9
(the authors' rllab scripts), GAE lambda 1 (rllab's default), 16 tasks stepped together.

Every sample and every training trajectory is counted (a trajectory counts once it gave at
least one sample). Validation trajectories (10 per iteration, for the learning curve) and test
trajectories are not training data and are counted apart.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Union, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from .. import _core
from ..errors import InvalidInputError
from . import episodes as ep
from .servo_torch import servo_action

try:  # the `rl` extra
    from sb3_contrib import TRPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as e:  # pragma: no cover - the extra is installed in the project venv
    raise ImportError("vservo.baselines.trpo needs the rl extra: pip install 'vservo[rl]'") from e

VARIANTS = ("servo", "position", "pixels", "features")
LABELS = {
    "servo": "feature dynamics + TRPO (servo weights)",
    "position": "TRPO end to end: ground-truth car position (MLP)",
    "pixels": "TRPO end to end: raw pixels (CNN)",
    "features": "TRPO end to end: deep features (CNN)",
}
#: Position scale of the ``position`` observation (the goal depth is about 30 m).
POSITION_SCALE = 30.0

#: A servo spec (see "The servo spec" in :mod:`vservo`): a str or a dict.
ServoSpec = Union[str, Dict[str, Any]]


def resolve_servo(model: "_core.BilinearDynamics",
                  servo: Optional[ServoSpec] = None) -> Dict[str, Any]:
    """The dict form of servo spec ``servo`` (None: the base config's), as the Rust parser
    reads it (:attr:`vservo.ServoPolicy.servo`: every key, 0.0 for none); a bad spec is a
    ValueError naming what is wrong."""
    h, w = model.levels[0]
    goal = np.zeros((model.channels, h, w), np.float32)
    return dict(_core.ServoPolicy(model, None, goal, None, servo).servo)


@dataclass
class TrpoConfig:
    """TRPO settings (defaults: the paper's and the authors' rllab scripts where they say)."""

    iterations: int = 50
    samples_per_iter: int = 4000
    n_envs: int = 16
    target_kl: float = 0.01
    gamma: float = 0.9
    gae_lambda: float = 1.0
    critic_lr: float = 1e-3
    critic_batch: int = 250
    n_critic_updates: int = 10
    cg_max_steps: int = 10
    seed: int = 0
    #: Fixed std of the servo-weights policy (paper: 0.2).
    servo_std: float = 0.2
    #: The servo variant's servo spec (a str or a dict, see "The servo spec" in
    #: :mod:`vservo`; None: the base config's; ``baselines trpo --run DIR``: the servo the
    #: run serves): the policy mean and the evaluations fly that servo (its window and
    #: feedforward; the torch solve is the clip mode's). :func:`train` records it resolved,
    #: as a dict.
    servo: Optional[ServoSpec] = None
    #: Initial std of the end-to-end policies (paper: 1).
    log_std_init: float = 0.0
    #: Side of the images the pixel CNN sees (128: the camera's; smaller: block means).
    pixel_size: int = 64
    #: Iterations after which the policy is tested on the 100 + 100 test trajectories.
    checkpoints: Sequence[int] = (1, 2, 5, 10, 20, 50, 100, 200, 500)
    #: Validation (10 trajectories) after every this many iterations (0: never).
    validate_every: int = 1
    #: Test trajectories per car set at each checkpoint (the protocol: 100).
    n_test: int = 100
    task: Optional[Dict[str, Any]] = None

    def n_steps(self) -> int:
        if self.samples_per_iter % self.n_envs:
            raise InvalidInputError(
                f"samples_per_iter ({self.samples_per_iter}) must be a multiple of n_envs "
                f"({self.n_envs})")
        return self.samples_per_iter // self.n_envs


# ---------------------------------------------------------------------------------------------
# Observations: what each policy sees, built from a batch Step of the Rust task.


class ObsBuilder:
    """Turns a :class:`vservo.baselines.episodes.Step` into the observation of every task
    (goal-dependent parts are cached per task at the first frame of an episode)."""

    space: spaces.Space

    def build(self, step: ep.Step) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def applied(self, actions: np.ndarray) -> None:
        """The actions (n, 4) the tasks took after the last :meth:`build` (for builders with
        state between steps; the others ignore it)."""


class GoalCache:
    """Per-task goal-derived arrays, recomputed for tasks that start an episode."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray]):
        self.fn = fn
        self.value: Optional[np.ndarray] = None

    def get(self, step: ep.Step) -> np.ndarray:
        fresh = np.flatnonzero(step.fresh)
        if self.value is None or self.value.shape[0] != step.n:
            self.value = self.fn(step.goals)
        elif fresh.size:
            self.value[fresh] = self.fn(step.goals[fresh])
        return self.value


class PositionObs(ObsBuilder):
    """Ground-truth car origin in the camera frame, now and at the goal, / 30 m: (6,)."""

    def __init__(self) -> None:
        self.space = spaces.Box(-np.inf, np.inf, (6,), np.float32)

    def build(self, step: ep.Step) -> np.ndarray:
        p = np.concatenate([step.truth["car_in_camera"], step.truth["goal_in_camera"]], axis=1)
        return np.nan_to_num(p / POSITION_SCALE).astype(np.float32)


class PixelObs(ObsBuilder):
    """Current and goal images stacked channels-first, uint8 (6, S, S) (block means to S)."""

    def __init__(self, size: int = 64):
        self.size = size
        self.space = spaces.Box(0, 255, (6, size, size), np.uint8)
        # Block means rounded to bytes, channels first: the Rust pixel blocks
        # (vs_dynamics::block_means_u8).
        self._goal = GoalCache(lambda g: _core.block_means(np.ascontiguousarray(g), size))

    def build(self, step: ep.Step) -> np.ndarray:
        cur = _core.block_means(np.ascontiguousarray(step.images), self.size)
        return np.ascontiguousarray(np.concatenate([cur, self._goal.get(step)], axis=1))


def fit_feature_standardizer(features: Callable[[np.ndarray], np.ndarray],
                             task: Optional[Dict[str, Any]] = None) -> "_core.Standardizer":
    """Per-channel mean/std of ``features`` over the frames of 10 data-policy trajectories of
    10 steps (seed 0, train cars): the normalization of the deep-feature CNN's input."""
    data = _core.generate_dynamics_data(
        task, {"trajectories": 10, "steps": 10, "cars": ep.TRAIN_CARS, "seed": 0, "parallel": 10},
        None, False)
    imgs = data.images.reshape((-1,) + data.images.shape[2:])
    return _core.Standardizer.fit(np.ascontiguousarray(features(imgs), np.float32))


class FeatureObs(ObsBuilder):
    """Standardized deep features of the current and goal images, float16 (2C, 32, 32)."""

    def __init__(self, features: Callable[[np.ndarray], np.ndarray],
                 standardizer: "_core.Standardizer"):
        self.features = features
        self.std = standardizer
        c = len(standardizer.mean)
        self.space = spaces.Box(-np.inf, np.inf, (2 * c, 32, 32), np.float16)
        self._goal = GoalCache(lambda g: self._std(g))

    def _std(self, images: np.ndarray) -> np.ndarray:
        f = np.ascontiguousarray(self.features(np.ascontiguousarray(images)), np.float32)
        return self.std.apply(f).astype(np.float16)

    def build(self, step: ep.Step) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate([self._std(step.images), self._goal.get(step)],
                                                   axis=1))


class ServoTermsObs(ObsBuilder):
    """The servo's terms of the current observation for ``model`` (zz, jz, jj, float64) and the
    standardized finest-level features of the current and goal images for the critic (y)."""

    def __init__(self, model: "_core.BilinearDynamics",
                 features: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                 servo: Optional[ServoSpec] = None):
        from ..pixels import pixel_features

        self.model = model
        # The terms come from one Rust servo per task under ``servo`` (None: the base
        # config's), which keeps its goal's pyramid and, with a feedforward, its state from
        # step to step (told the actions taken, :meth:`applied`).
        self.servo = servo
        self._batch: Optional["_core.ServoTermsBatch"] = None
        self._n = 0  # the tasks _batch serves
        self.features = features or pixel_features
        n_cl, c = model.n_cl, model.channels
        std = model.standardizer
        self.std = std if std is not None else _core.Standardizer([0.0] * c, [1.0] * c)
        self.space = spaces.Dict({
            "zz": spaces.Box(-np.inf, np.inf, (n_cl,), np.float64),
            "jz": spaces.Box(-np.inf, np.inf, (n_cl, 4), np.float64),
            "jj": spaces.Box(-np.inf, np.inf, (n_cl, 10), np.float64),
            "y": spaces.Box(-np.inf, np.inf, (2 * c, 32, 32), np.float16),
        })
        self._goal = GoalCache(lambda g: self._raw(g))

    def _raw(self, images: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(self.features(np.ascontiguousarray(images)), np.float32)

    def build(self, step: ep.Step) -> Dict[str, np.ndarray]:
        f = self._raw(step.images)
        g = self._goal.get(step)
        fresh = np.flatnonzero(step.fresh)
        if self._batch is None or self._n != len(f):
            self._batch = _core.ServoTermsBatch(self.model, len(f), self.servo)
            self._n, fresh = len(f), np.arange(len(f))
        if fresh.size:
            self._batch.set_goals([int(i) for i in fresh], np.ascontiguousarray(g[fresh]))
        zz, jz, jj = self._batch.terms(f)
        y = np.concatenate([self.std.apply(f), self.std.apply(g)], axis=1).astype(np.float16)
        return {"zz": zz, "jz": jz, "jj": jj, "y": y}

    def applied(self, actions: np.ndarray) -> None:
        """The actions (n, 4) the tasks took after the last :meth:`build` (clipped to the box,
        as the task clips them): the feedforward predicts from them."""
        if self._batch is not None:
            self._batch.applied(np.ascontiguousarray(np.clip(actions, -1.0, 1.0), np.float32))


# ---------------------------------------------------------------------------------------------
# The task as a stable-baselines3 VecEnv (SB3's own auto-reset semantics).


class TaskVecEnv(VecEnv):
    """``n_envs`` car-following tasks (one :class:`vservo.VecTask`) as an SB3 VecEnv: an
    episode that ends is replaced in the same step by the next training episode (seeds
    ``seed_base``, ``seed_base + 1``, ..., disjoint from validation and test). Reward: minus
    the step cost. Counts samples and trajectories."""

    def __init__(self, builder: ObsBuilder, n_envs: int = 16, car_set: str = ep.TRAIN_CARS,
                 task: Optional[Dict[str, Any]] = None, seed_base: int = ep.TRPO_BASE):
        self.builder = builder
        self.vt = _core.VecTask(n_envs, task)
        self.car_set = car_set
        self.seed_base = seed_base
        self.render_mode = None
        super().__init__(n_envs, builder.space, spaces.Box(-1.0, 1.0, (4,), np.float32))
        self.samples = 0
        self.finished_costs: List[float] = []
        self._actions: Optional[np.ndarray] = None
        # The project's one episode loop, on an endless stream of training episodes; a
        # reset starts a new stream where the last one stopped (no seed runs twice).
        self.queue = _core.EpisodeQueue.stream(n_envs, car_set, seed_base)
        self._before = (0, 0)  # (trajectories with samples, completed) of earlier streams

    @property
    def completed(self) -> int:
        """Training trajectories finished so far."""
        return self._before[1] + self.queue.ended

    def trajectories(self) -> int:
        """Training trajectories that gave at least one sample so far."""
        return self._before[0] + self.queue.ended + sum(s > 0 for s in self.queue.steps())

    def _obs(self, fresh: np.ndarray) -> Any:
        step = ep.Step(self.vt.observations(), self.vt.goals(), self.vt.truth(), fresh,
                       np.ones(self.num_envs, bool), [None] * self.num_envs, self.vt)
        return self.builder.build(step)

    def reset(self):
        if self.queue.started:
            self._before = (self.trajectories(), self.completed)
            self.queue = _core.EpisodeQueue.stream(self.num_envs, self.car_set,
                                                   self.seed_base + self.queue.started)
        self.queue.refill(self.vt)
        return self._obs(np.ones(self.num_envs, bool))

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.ascontiguousarray(np.clip(actions, -1, 1), np.float32)

    def step_wait(self):
        cost, done, why, episode = self.queue.step(self.vt, self._actions)
        self.builder.applied(self._actions)
        self.samples += self.num_envs
        infos: List[Dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(done):
            total, length, _why = self.queue.outcome(episode[i])
            infos[i]["episode"] = {"r": -total, "l": length}
            infos[i]["termination"] = why[i]
            self.finished_costs.append(total)
        # Every task that ended starts the next training episode in the same step.
        fresh = np.zeros(self.num_envs, bool)
        for slot, _k in self.queue.refill(self.vt):
            fresh[slot] = True
        return self._obs(fresh), (-cost).astype(np.float32), done.astype(bool), infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> List[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"TaskVecEnv has no per-env method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None) -> List[bool]:
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices) -> List[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)


# ---------------------------------------------------------------------------------------------
# Networks.


class PaperCnn(BaseFeaturesExtractor):
    """The paper's CNN body: 2 conv layers of 16 4x4 stride-2 filters and 2 fully connected
    layers of 32, ReLU (the output layer, a linear map, is the policy's or critic's head).
    Input (C, S, S), uint8 images (scaled to [0, 1] by SB3) or float features."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 32):
        super().__init__(observation_space, features_dim)
        c = observation_space.shape[0]
        self.conv = nn.Sequential(nn.Conv2d(c, 16, 4, 2), nn.ReLU(), nn.Conv2d(16, 16, 4, 2),
                                  nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.conv(torch.zeros((1,) + tuple(observation_space.shape))).shape[1]
        self.fc = nn.Sequential(nn.Linear(n, 32), nn.ReLU(), nn.Linear(32, features_dim),
                                nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return self.fc(self.conv(x.float()))


class _NoFeatures(BaseFeaturesExtractor):
    def __init__(self, observation_space: spaces.Space):
        super().__init__(observation_space, 1)

    def forward(self, obs):  # pragma: no cover - never called
        raise RuntimeError("unused")


class ServoWeightsPolicy(ActorCriticPolicy):
    """TRPO's policy on the servo's weights: mean = the servo (clipped), w = a^2,
    lambda = b^2 (``servo_sqrt_w`` = a, ``servo_sqrt_lambda`` = b), fixed std (a buffer, not
    learned); critic (``value_cnn``, ``value_head``): the paper's CNN on obs ``y``."""

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Box,
                 lr_schedule: Callable[[float], float], servo_std: float = 0.2, **kwargs: Any):
        self._servo_std = servo_std
        kwargs.setdefault("features_extractor_class", _NoFeatures)
        kwargs["net_arch"] = []
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Callable[[float], float]) -> None:
        space = cast(spaces.Dict, self.observation_space)
        n_cl = int(np.prod(cast(spaces.Box, space["zz"]).shape))
        self.servo_sqrt_w = nn.Parameter(torch.ones(n_cl))
        self.servo_sqrt_lambda = nn.Parameter(torch.ones(4))
        self.register_buffer("log_std", torch.full((4,), math.log(self._servo_std)))
        self.value_cnn = PaperCnn(cast(spaces.Box, space["y"]))
        self.value_head = nn.Linear(32, 1)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def theta(self) -> "_core.Theta":
        """The current theta = (a^2, b^2) as a Rust Theta."""
        w = (self.servo_sqrt_w.detach().double() ** 2).tolist()
        lam = (self.servo_sqrt_lambda.detach().double() ** 2).tolist()
        return _core.Theta(w, lam)

    def _mean(self, obs: Dict[str, torch.Tensor]) -> torch.Tensor:
        w = self.servo_sqrt_w.double() ** 2
        lam = self.servo_sqrt_lambda.double() ** 2
        return servo_action(obs["jz"].double(), obs["jj"].double(), w, lam).float()

    def get_distribution(self, obs):  # noqa: D102
        return self.action_dist.proba_distribution(self._mean(obs), self.log_std)

    def predict_values(self, obs) -> torch.Tensor:  # noqa: D102
        return self.value_head(self.value_cnn(obs["y"].float()))

    def forward(self, obs, deterministic: bool = False):  # noqa: D102
        dist = self.get_distribution(obs)
        actions = dist.get_actions(deterministic=deterministic)
        return actions, self.predict_values(obs), dist.log_prob(actions)

    def evaluate_actions(self, obs, actions):  # noqa: D102
        dist = self.get_distribution(obs)
        return self.predict_values(obs), dist.log_prob(actions), dist.entropy()

    def _predict(self, observation, deterministic: bool = False) -> torch.Tensor:
        return self.get_distribution(observation).get_actions(deterministic=deterministic)


# ---------------------------------------------------------------------------------------------
# Training with bookkeeping.


class SB3BatchPolicy:
    """An SB3 policy and its observation builder as a batch policy (deterministic: the mean)."""

    def __init__(self, policy: ActorCriticPolicy, builder: ObsBuilder):
        self.policy = policy
        self.builder = builder

    def act(self, step: ep.Step) -> np.ndarray:
        obs = self.builder.build(step)
        with torch.no_grad():
            a, _ = self.policy.predict(obs, deterministic=True)
        a = np.asarray(a, dtype=np.float32)
        self.builder.applied(a)
        return a


@dataclass
class IterationLog:
    """One TRPO iteration: samples and training trajectories used so far, the mean cost of the
    training trajectories that finished in it, and the validation cost after the update."""

    iteration: int
    samples: int
    trajectories: int
    train_cost: Optional[float]
    validation: Optional[Dict[str, float]] = None
    seconds: float = 0.0


@dataclass
class TrpoResult:
    """What :func:`train` returns (and the run directory's JSON holds)."""

    variant: str
    label: str
    config: Dict[str, Any]
    history: List[IterationLog] = field(default_factory=list)
    checkpoints: List[Dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    train_s: float = 0.0
    validation_trajectories: int = 0
    test_trajectories: int = 0
    extra: Dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> Dict[str, Any]:
        d = asdict(self)
        return d


class _Bookkeeping(BaseCallback):
    def __init__(self, run: "_Run"):
        super().__init__()
        self.run = run

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        self.run.after_update(self.model._n_updates)

    def _on_rollout_end(self) -> None:
        self.run.after_rollout(self.model._n_updates + 1)

    def _on_training_end(self) -> None:
        self.run.after_update(self.model._n_updates)


class _Run:
    """One TRPO run: the algorithm, its env, and what gets logged after each update."""

    def __init__(self, variant: str, cfg: TrpoConfig, builder_fn: Callable[[], ObsBuilder],
                 evaluator: Callable[["_Run", List[ep.Episode]], List[float]], progress: bool):
        self.variant = variant
        self.cfg = cfg
        self.builder_fn = builder_fn
        self.evaluator = evaluator
        self.progress = progress
        self.env = TaskVecEnv(builder_fn(), cfg.n_envs, ep.TRAIN_CARS, cfg.task)
        self.result = TrpoResult(variant, LABELS[variant], _cfg_json(cfg))
        self._rollout_stats: Dict[int, Dict[str, Any]] = {}
        self._logged: set = set()
        self._t0 = time.perf_counter()
        self._eval_s = 0.0
        self.model: Any = None
        self._finished_before = 0
        self._vt: Any = None

    def after_rollout(self, iteration: int) -> None:
        costs = self.env.finished_costs[self._finished_before:]
        self._finished_before = len(self.env.finished_costs)
        self._rollout_stats[iteration] = {
            "samples": self.env.samples, "trajectories": self.env.trajectories(),
            "train_cost": float(np.mean(costs)) if costs else None}

    def after_update(self, k: int) -> None:
        if k in self._logged:
            return
        self._logged.add(k)
        te = time.perf_counter()
        st = self._rollout_stats.get(k, {"samples": 0, "trajectories": 0, "train_cost": None})
        log = IterationLog(k, st["samples"], st["trajectories"], st["train_cost"])
        every = self.cfg.validate_every
        if every and (k % every == 0 or k == self.cfg.iterations):
            costs = self.evaluator(self, ep.validation_episodes())
            self.result.validation_trajectories += len(costs)
            m, s = ep.mean_stderr(costs)
            log.validation = {"mean": m, "stderr": s}
        if k in self.cfg.checkpoints or k == self.cfg.iterations:
            row: Dict[str, Any] = {"iteration": k, "samples": st["samples"],
                                   "trajectories": st["trajectories"]}
            for cs in ep.CAR_SETS:
                costs = self.evaluator(self, ep.test_episodes(cs, self.cfg.n_test))
                self.result.test_trajectories += len(costs)
                m, s = ep.mean_stderr(costs)
                row[cs] = {"mean": m, "stderr": s, "costs": costs}
            if self.variant == "servo":
                th = self.model.policy.theta()
                row["theta"] = {"w": th.w.tolist(), "lambda": th.lambda_.tolist()}
            self.result.checkpoints.append(row)
        self._eval_s += time.perf_counter() - te
        log.seconds = time.perf_counter() - self._t0
        self.result.history.append(log)
        if self.progress:
            v = log.validation["mean"] if log.validation else float("nan")
            tc = f"{log.train_cost:.2f}" if log.train_cost is not None else "-"
            print(f"[trpo {self.variant}] iter {k:4d}  samples {log.samples:7d}  "
                  f"trajectories {log.trajectories:5d}  train cost {tc}  validation {v:.2f}  "
                  f"{log.seconds:.0f} s", flush=True)


def _cfg_json(cfg: TrpoConfig) -> Dict[str, Any]:
    d = asdict(cfg)
    d["checkpoints"] = list(cfg.checkpoints)
    return d


def _sb3_evaluator(run: _Run, episodes: List[ep.Episode]) -> List[float]:
    pol = SB3BatchPolicy(run.model.policy, run.builder_fn())
    return ep.run_episodes(pol, episodes, n_envs=run.cfg.n_envs, task=run.cfg.task,
                           vec_task=_eval_task(run)).costs


def _eval_task(run: _Run) -> Any:
    """The run's VecTask for validation and tests (made once)."""
    if run._vt is None:
        run._vt = _core.VecTask(run.cfg.n_envs, run.cfg.task)
    return run._vt


def _servo_evaluator(model: "_core.BilinearDynamics",
                     features: Optional[Callable[[np.ndarray], np.ndarray]],
                     servo: Optional[ServoSpec] = None):
    def evaluate(run: _Run, episodes: List[ep.Episode]) -> List[float]:
        th = run.model.policy.theta()
        sets = {e.car_set for e in episodes}
        out: List[float] = []
        for cs in sorted(sets):
            seeds = [e.seed for e in episodes if e.car_set == cs]
            r = _core.evaluate(model, th, features, cs, len(seeds), seeds, run.cfg.task,
                               run.cfg.n_envs, False, servo)
            out += r["costs"]
        return out

    return evaluate


def train(variant: str, cfg: Optional[TrpoConfig] = None,
          model: Optional["_core.BilinearDynamics"] = None,
          features: Optional[Callable[[np.ndarray], np.ndarray]] = None,
          standardizer: Optional["_core.Standardizer"] = None,
          progress: bool = True) -> TrpoResult:
    """Train one TRPO variant (see the module docs) for ``cfg.iterations`` iterations of
    ``cfg.samples_per_iter`` samples; validate after every iteration, test at the
    checkpoints and at the end.

    ``servo`` needs ``model`` (a BilinearDynamics) and, for deep models, ``features`` (the
    model's feature callable), and flies ``cfg.servo`` (recorded resolved in the result's
    ``config["servo"]``); ``features`` needs ``features`` (a callable; its input is
    standardized with ``standardizer``, by default one fitted on 110 data-policy frames)."""
    cfg = cfg or TrpoConfig()
    if variant not in VARIANTS:
        raise InvalidInputError(f"unknown TRPO variant {variant!r}; offered: {', '.join(VARIANTS)}")
    if cfg.iterations < 1:
        raise InvalidInputError(f"iterations must be >= 1, got {cfg.iterations}")
    if cfg.servo is not None and variant != "servo":
        raise InvalidInputError(f"servo (the servo spec) applies to the servo variant only, not "
                                f"{variant!r}")
    t0 = time.perf_counter()
    policy_kwargs: Dict[str, Any]
    if variant == "servo":
        if model is None:
            raise InvalidInputError("the servo variant needs a dynamics model (model=...)")
        if model.feature_kind != "pixels" and features is None:
            raise InvalidInputError(f"this model uses {model.feature_kind!r} features: pass "
                                    "features=<callable>")
        spec = resolve_servo(model, cfg.servo)
        if spec["mode"] != "clip":
            raise InvalidInputError(f"servo mode {spec['mode']!r}: the torch servo (the policy "
                                    "mean) solves the clip mode only")
        # The run records the servo it flew, resolved (every key), whatever form was given.
        cfg = dataclasses.replace(cfg, servo=spec)

        def builder_fn() -> ObsBuilder:
            return ServoTermsObs(model, features, spec)

        policy: Any = ServoWeightsPolicy
        policy_kwargs = {"servo_std": cfg.servo_std}
        evaluator = _servo_evaluator(model, features, spec)
    elif variant == "position":
        builder_fn = PositionObs
        policy = "MlpPolicy"
        policy_kwargs = {"net_arch": {"pi": [32, 32], "vf": [32, 32]}, "activation_fn": nn.Tanh,
                         "log_std_init": cfg.log_std_init}
        evaluator = _sb3_evaluator
    else:
        if variant == "pixels":
            def builder_fn() -> ObsBuilder:
                return PixelObs(cfg.pixel_size)
        else:
            if features is None:
                raise InvalidInputError("the features variant needs features=<callable>")
            std = standardizer or fit_feature_standardizer(features, cfg.task)

            def builder_fn() -> ObsBuilder:
                return FeatureObs(features, std)
        policy = "CnnPolicy"
        policy_kwargs = {"features_extractor_class": PaperCnn, "net_arch": [],
                         "share_features_extractor": False, "log_std_init": cfg.log_std_init}
        evaluator = _sb3_evaluator
    run = _Run(variant, cfg, builder_fn, evaluator, progress)
    algo = TRPO(policy, run.env, learning_rate=cfg.critic_lr, n_steps=cfg.n_steps(),
                batch_size=cfg.critic_batch, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                target_kl=cfg.target_kl, n_critic_updates=cfg.n_critic_updates,
                cg_max_steps=cfg.cg_max_steps, policy_kwargs=policy_kwargs, seed=cfg.seed,
                device="cpu", verbose=0)
    run.model = algo
    algo.learn(total_timesteps=cfg.iterations * cfg.samples_per_iter,
               callback=_Bookkeeping(run))
    run.result.wall_s = time.perf_counter() - t0
    run.result.train_s = run.result.wall_s - run._eval_s
    run.result.extra["samples"] = run.env.samples
    run.result.extra["trajectories"] = run.env.trajectories()
    run.result.extra["policy"] = algo.policy
    run.result.extra["builder_fn"] = builder_fn
    return run.result
