"""gymnasium environments over the Rust car-following task (SPEC 1).

* :class:`CarFollowEnv`: one task, registered as ``vservo/CarFollow-v0``.
* :class:`CarFollowVecEnv`: N tasks stepped inside Rust in one call (rayon) with their views
  rendered in one batch, as a :class:`gymnasium.vector.VectorEnv` with gymnasium 1.x's
  next-step autoreset.

Observation: ``{"image": uint8 (128, 128, 3), "goal": uint8 (128, 128, 3)}``; action: the
normalized ``(vx, vy, vz, wz)`` in [-1, 1]^4 (bounds 10 m/s and pi/2 rad/s); reward: minus the
step cost; ``terminated`` on the early-termination rules (car too close or out of view),
``truncated`` at the horizon T = 100. ``info`` holds the ground truth: the car origin in the
camera frame (``car_in_camera``, metres, X right, Y down, Z forward) and at reset
(``goal_in_camera``), the visible bbox (``bbox``, ``[u0, v0, u1, v1]``, -1 when hidden),
``cost``, ``car_model``, ``car_set``, ``t``, ``termination``.

Seeding follows gymnasium: ``reset(seed=s)`` seeds the env's ``np_random``, and every reset
draws the episode seed (which fixes the car, its place and the initial pose) from it; pass
``options={"episode_seed": k}`` to replay a given episode (e.g. the project's test seeds).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core

CAR_SETS = ("train", "novel")
_MAX_SEED = 2**63 - 1


def _task_params(car_speed: Optional[float], task: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    params = dict(task or {})
    if car_speed is not None:
        params["car_speed"] = float(car_speed)
    return params


def _check_car_set(car_set: str) -> str:
    if car_set not in CAR_SETS:
        raise _errors().InvalidInputError(f"car_set must be 'train' or 'novel', got {car_set!r}")
    return car_set


def _errors():
    from . import errors

    return errors


def _spaces(size: Tuple[int, int]) -> Tuple[spaces.Dict, spaces.Box]:
    h, w = size
    img = spaces.Box(0, 255, (h, w, 3), np.uint8)
    obs = spaces.Dict({"image": img, "goal": img})
    act = spaces.Box(-1.0, 1.0, (4,), np.float32)
    return obs, act


def _action_array(action: Any, n: int) -> np.ndarray:
    a = np.asarray(action, dtype=np.float32)
    if a.size != 4 * n:
        raise _errors().InvalidInputError(
            f"action must have {4 * n} components ({n} x (vx, vy, vz, wz)), got shape {a.shape}"
        )
    a = np.ascontiguousarray(a.reshape(n, 4))
    if not np.all(np.isfinite(a)):
        raise _errors().InvalidInputError(f"action must be finite, got {a.tolist()}")
    return a


class CarFollowEnv(gym.Env):
    """Follow a car with the quadcopter camera (one task). See the module docs."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, car_set: str = "train", car_speed: Optional[float] = None,
                 task: Optional[Dict[str, Any]] = None, render_mode: Optional[str] = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise _errors().InvalidInputError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.car_set = _check_car_set(car_set)
        self.render_mode = render_mode
        self._task = _core.VecTask(1, _task_params(car_speed, task))
        p = self._task.params
        self._size = (int(p["intrinsics"]["height"]), int(p["intrinsics"]["width"]))
        self.horizon = int(p["horizon"])
        self.observation_space, self.action_space = _spaces(self._size)
        self._obs: Optional[Dict[str, np.ndarray]] = None
        self._done = True

    def _observe(self) -> Dict[str, np.ndarray]:
        self._obs = {"image": self._task.observations()[0], "goal": self._task.goals()[0]}
        return self._obs

    def _info(self, cost: float = 0.0, termination: Optional[str] = None) -> Dict[str, Any]:
        t = self._task.truth()
        return {
            "cost": float(cost),
            "car_in_camera": t["car_in_camera"][0],
            "goal_in_camera": t["goal_in_camera"][0],
            "bbox": t["bbox"][0],
            "occluded": bool(t["occluded"][0]),
            "collided": bool(t["collided"][0]),
            "car_model": t["car_model"][0],
            "car_set": t["car_set"][0],
            "t": int(t["t"][0]),
            "termination": termination,
        }

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        options = options or {}
        car_set = _check_car_set(options.get("car_set", self.car_set))
        episode_seed = options.get("episode_seed")
        if episode_seed is None:
            episode_seed = int(self.np_random.integers(0, _MAX_SEED))
        self._task.reset([0], [car_set], [int(episode_seed)])
        self._done = False
        return self._observe(), self._info()

    def step(self, action):
        if self._done:
            raise _errors().InvalidInputError("step() after the episode ended: call reset()")
        cost, done, term, _active, _t = self._task.step(_action_array(action, 1))
        c = float(cost[0])
        self._done = bool(done[0])
        terminated = self._done and term[0] != "horizon"
        truncated = term[0] == "horizon"
        return self._observe(), -c, terminated, truncated, self._info(c, term[0])

    def render(self):
        if self._obs is None:
            raise _errors().InvalidInputError("render() before reset()")
        return self._obs["image"].copy()


class CarFollowVecEnv(VectorEnv):
    """N car-following tasks stepped together inside Rust (batched rendering, rayon), with
    gymnasium 1.x's next-step autoreset: the step after an episode ends resets that sub-env
    (its action is ignored; reward 0, not terminated, not truncated)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, car_set: str = "train", car_speed: Optional[float] = None,
                 task: Optional[Dict[str, Any]] = None, render_mode: Optional[str] = None):
        if num_envs < 1:
            raise _errors().InvalidInputError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.car_set = _check_car_set(car_set)
        self.render_mode = render_mode
        self._task = _core.VecTask(self.num_envs, _task_params(car_speed, task))
        p = self._task.params
        size = (int(p["intrinsics"]["height"]), int(p["intrinsics"]["width"]))
        self.single_observation_space, self.single_action_space = _spaces(size)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: List[np.random.Generator] = [np.random.default_rng() for _ in range(self.num_envs)]
        self._sets = [self.car_set] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._images = np.zeros((self.num_envs, *size, 3), np.uint8)
        self._goals = np.zeros((self.num_envs, *size, 3), np.uint8)

    def _episode_seeds(self, idx: Sequence[int]) -> List[int]:
        return [int(self._rngs[i].integers(0, _MAX_SEED)) for i in idx]

    def _observe(self) -> Dict[str, np.ndarray]:
        self._task.observations(self._images)
        self._task.goals(self._goals)
        return {"image": self._images.copy(), "goal": self._goals.copy()}

    def _infos(self, cost: np.ndarray, term: List[Optional[str]]) -> Dict[str, Any]:
        t = self._task.truth()
        mask = np.ones(self.num_envs, dtype=bool)
        infos: Dict[str, Any] = {
            "cost": cost.astype(np.float64),
            "car_in_camera": t["car_in_camera"],
            "goal_in_camera": t["goal_in_camera"],
            "bbox": t["bbox"],
            "occluded": t["occluded"],
            "collided": t["collided"],
            "car_model": np.array(t["car_model"], dtype=object),
            "car_set": np.array(t["car_set"], dtype=object),
            "t": np.array(t["t"], dtype=np.int64),
            "termination": np.array(term, dtype=object),
        }
        for k in list(infos):
            infos["_" + k] = mask
        return infos

    def reset(self, *, seed: Optional[Union[int, Sequence[Optional[int]]]] = None,
              options: Optional[Dict[str, Any]] = None):
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed)
            if len(seeds) != self.num_envs:
                raise _errors().InvalidInputError(f"seed list must have {self.num_envs} entries")
            self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        options = options or {}
        car_set = options.get("car_set", self.car_set)
        sets = list(car_set) if isinstance(car_set, (list, tuple)) else [car_set] * self.num_envs
        self._sets = [_check_car_set(s) for s in sets]
        idx = list(range(self.num_envs))
        eps = options.get("episode_seeds") or self._episode_seeds(idx)
        self._task.reset(idx, self._sets, [int(s) for s in eps])
        self._autoreset[:] = False
        return self._observe(), self._infos(np.zeros(self.num_envs), [None] * self.num_envs)

    def step(self, actions):
        a = _action_array(actions, self.num_envs)
        # Sub-envs that ended last step are skipped by the Rust step (finished tasks do not
        # move) and reset below, as next-step autoreset defines.
        resetting = np.flatnonzero(self._autoreset).tolist()
        cost, done, term, active, _t = self._task.step(a)
        if resetting:
            self._task.reset(resetting, [self._sets[i] for i in resetting],
                             self._episode_seeds(resetting))
        stepped = active & ~self._autoreset
        reward = np.where(stepped, -cost, 0.0).astype(np.float64)
        ended = stepped & done
        truncated = np.array([stepped[i] and term[i] == "horizon" for i in range(self.num_envs)])
        terminated = ended & ~truncated
        self._autoreset = ended
        term = [term[i] if stepped[i] else None for i in range(self.num_envs)]
        return (self._observe(), reward, terminated, truncated,
                self._infos(np.where(stepped, cost, 0.0), term))

    def render(self):
        return self._images.copy()


def register() -> None:
    """Register ``vservo/CarFollow-v0`` (idempotent); ``gymnasium.make_vec`` with
    ``vectorization_mode="vector_entry_point"`` gives :class:`CarFollowVecEnv`."""
    if "vservo/CarFollow-v0" not in gym.registry:
        gym.register(
            id="vservo/CarFollow-v0",
            entry_point="vservo.env:CarFollowEnv",
            vector_entry_point="vservo.env:CarFollowVecEnv",
            max_episode_steps=None,
            disable_env_checker=False,
        )
