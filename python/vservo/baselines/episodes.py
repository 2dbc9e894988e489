"""Episodes of the car-following task driven by a Python policy, batched over one
:class:`vservo.VecTask` (the states step in Rust in parallel, the views render in one batch).

A *batch policy* sees every task of the batch at once through a :class:`Step` and returns one
normalized action per task. This is how the OpenCV IBVS sources and the TRPO policies are
evaluated with the project's fixed seeds (SPEC 7): the same episodes, the same cost and the
same termination rules as the Rust evaluation (``vservo.evaluate``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Protocol, Sequence, Tuple

import numpy as np

from .. import _core
from ..errors import InvalidInputError

#: Seeds of the evaluation protocol, read from the Rust protocol (vs_protocol::Seeds).
_SEEDS = _core.protocol_seeds()
VALIDATION_BASE: int = _SEEDS["validation_base"]
N_VALIDATION: int = _SEEDS["n_validation"]
TEST_BASE: int = _SEEDS["test_base"]
N_TEST: int = _SEEDS["n_test"]
#: The first seed of TRPO's endless stream of training episodes, above every other range of
#: the protocol (vs_protocol::Seeds::TRPO_BASE).
TRPO_BASE: int = _SEEDS["trpo_base"]
#: The protocol's car sets, train first, the order of every results table
#: (vs_protocol::CarSet::ALL).
CAR_SETS: Tuple[str, ...] = tuple(_core.protocol_car_sets())
TRAIN_CARS, NOVEL_CARS = CAR_SETS


@dataclass(frozen=True)
class Episode:
    """One episode: the car set, the episode seed (car, place, initial pose) and a tag the
    policy may read (e.g. the gain of a gain search)."""

    car_set: str
    seed: int
    tag: Any = None


def validation_episodes() -> List[Episode]:
    """The 10 validation episodes (train cars, seeds 1000..1009)."""
    return [Episode(TRAIN_CARS, VALIDATION_BASE + i) for i in range(N_VALIDATION)]


def test_episodes(car_set: str, n: int = N_TEST) -> List[Episode]:
    """The first ``n`` of the 100 test episodes (seeds 1000000.., the same for both sets)."""
    if not 1 <= n <= N_TEST:
        raise InvalidInputError(f"n must be in 1..={N_TEST}, got {n}")
    return [Episode(car_set, TEST_BASE + i) for i in range(n)]


@dataclass
class Step:
    """What a batch policy sees at one step, for all ``n`` tasks of the batch.

    ``images``/``goals``: uint8 (n, H, W, 3); ``truth``: the ground truth of
    :meth:`vservo.VecTask.truth` (``car_in_camera``, ``goal_in_camera``, ``bbox`` ...);
    ``fresh``: bool (n,), True for tasks whose episode began at this step (reset the per-task
    state); ``active``: bool (n,), False for tasks without a running episode (their action is
    ignored); ``tags``: each task's :attr:`Episode.tag`; ``task``: the VecTask, for the
    per-pixel ground truth a source may ask for (:meth:`depths`, :meth:`goal_masks`)."""

    images: np.ndarray
    goals: np.ndarray
    truth: Dict[str, Any]
    fresh: np.ndarray
    active: np.ndarray
    tags: List[Any]
    task: Any
    _cache: Dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.images.shape[0])

    def depths(self) -> np.ndarray:
        """Depth of the current images, float32 (n, H, W) (camera Z, metres; inf: sky)."""
        if "depths" not in self._cache:
            self._cache["depths"] = self.task.depths()
        return self._cache["depths"]

    def goal_depths(self) -> np.ndarray:
        """Depth of the goal images, float32 (n, H, W)."""
        if "goal_depths" not in self._cache:
            self._cache["goal_depths"] = self.task.depths(goal=True)
        return self._cache["goal_depths"]

    def goal_masks(self) -> np.ndarray:
        """The goal images' instance masks, uint8 (n, H, W), 1 on the target car."""
        if "goal_masks" not in self._cache:
            self._cache["goal_masks"] = self.task.instance_masks(goal=True)
        return self._cache["goal_masks"]


class BatchPolicy(Protocol):
    """A policy over a batch of tasks."""

    def act(self, step: Step) -> np.ndarray:
        """Normalized actions float32 (n, 4) for every task (inactive ones are ignored)."""


@dataclass
class EpisodeResult:
    """One episode's outcome."""

    episode: Episode
    cost: float
    steps: int
    termination: Optional[str]


@dataclass
class RunStats:
    """Episodes run by :func:`run_episodes`, in the order given, and where the time went."""

    results: List[EpisodeResult]
    wall_s: float
    policy_s: float
    steps: int

    @property
    def costs(self) -> List[float]:
        return [r.cost for r in self.results]

    @property
    def failures(self) -> int:
        """Episodes the task ended early (car too close or out of view)."""
        return sum(r.termination not in (None, "horizon") for r in self.results)

    @property
    def policy_rate(self) -> float:
        """Policy calls per second (features included, simulator excluded), per task step."""
        return self.steps / self.policy_s if self.policy_s > 0 else float("inf")

    @property
    def loop_rate(self) -> float:
        """Steps per second of the whole loop (simulation, rendering, policy)."""
        return self.steps / self.wall_s if self.wall_s > 0 else float("inf")


def mean_stderr(costs: Sequence[float]) -> Tuple[float, float]:
    """Mean and standard error (sample std with n - 1, over sqrt n; 0 for one value), from
    the Rust protocol (vs_protocol::EvalStats), as every results table reports them."""
    if len(costs) == 0:
        raise InvalidInputError("no costs")
    return _core.eval_stats([float(c) for c in costs])


def run_episodes(policy: BatchPolicy, episodes: Sequence[Episode], n_envs: int = 16,
                 task: Optional[Dict[str, Any]] = None, vec_task: Any = None,
                 on_step: Optional[Callable[[int], None]] = None) -> RunStats:
    """Run ``policy`` without exploration noise on ``episodes``, ``n_envs`` at a time, and
    return each episode's undiscounted cost (the sum of the task's step costs, early
    termination rules and terminal multiplier included).

    The loop is the project's one episode loop (:class:`vservo._core.EpisodeQueue`, the
    Rust evaluation's): a task whose episode ends starts the next one at once (the policy
    sees it as ``fresh``), costs are summed and episodes ended in Rust. ``on_step``, if given,
    is called after every step with the number of episodes ended so far (progress bars)."""
    if n_envs < 1:
        raise InvalidInputError(f"n_envs must be >= 1, got {n_envs}")
    episodes = list(episodes)
    if not episodes:
        raise InvalidInputError("no episodes to run")
    vt = vec_task if vec_task is not None else _core.VecTask(min(n_envs, len(episodes)), task)
    n = len(vt)
    queue = _core.EpisodeQueue(n, [e.car_set for e in episodes], [int(e.seed) for e in episodes])
    tags: List[Any] = [None] * n
    t0 = time.perf_counter()
    policy_s, steps = 0.0, 0
    while True:
        fresh = np.zeros(n, dtype=bool)
        for slot, k in queue.refill(vt):
            fresh[slot] = True
            tags[slot] = episodes[k].tag
        running = np.zeros(n, dtype=bool)
        for slot, _k in queue.running():
            running[slot] = True
        if not running.any():
            break
        step = Step(vt.observations(), vt.goals(), vt.truth(), fresh, running, list(tags), vt)
        tp = time.perf_counter()
        actions = np.asarray(policy.act(step), dtype=np.float32)
        policy_s += time.perf_counter() - tp
        if actions.shape != (n, 4):
            raise InvalidInputError(f"policy returned actions of shape {actions.shape}, "
                                    f"expected ({n}, 4)")
        queue.step(vt, np.ascontiguousarray(actions, np.float32))
        steps += int(running.sum())
        if on_step is not None:
            on_step(queue.ended)
    wall = time.perf_counter() - t0
    results = []
    for e, outcome in zip(episodes, queue.outcomes()):
        if outcome is None:  # the queue drains only when every episode has ended
            raise RuntimeError(f"episode {e.tag!r} has no outcome after the queue drained")
        cost, length, why = outcome
        results.append(EpisodeResult(e, cost, length, why))
    return RunStats(results, wall, policy_s, steps)
