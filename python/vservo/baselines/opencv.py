"""IBVS on OpenCV point sources (SPEC 6; the paper's appendix table of IBVS): the Rust law
``vs_fqi::classical::law::ibvs_action`` (through :class:`vservo._core.QuadKinematics`) driven
by points found in the camera image by OpenCV (the ``vservo[cv]`` extra).

Sources (one instance per task; :meth:`PointSource.reset` at the first frame of an episode):

* :class:`TrackerSource`: the 4 corners of a tracker's box, initialised with the first
  frame's ground-truth box (CSRT by default: the most accurate tracker of opencv-contrib 5
  that needs no model file; C-COT, the paper's, is not in OpenCV). Depth of every corner:
  the car origin's ground-truth depth, goal depth Z* (as the Rust ground-truth box source).
* :class:`KeypointSource`: ORB, SIFT or AKAZE keypoints of the car in the goal image (those
  on the goal image's instance mask, the first frame's ground-truth car pixels) matched in
  every frame against all of its keypoints (Lowe's ratio test), as the paper does. SURF is
  patented and not built in opencv-contrib-python 5 (``cv2.xfeatures2d.SURF_create`` raises
  "not implemented"), so AKAZE takes its row. Depths: the ground-truth depth buffer at each
  keypoint (current frame and goal frame).

A source that loses the car (tracker failure, a degenerate box, fewer than ``min_matches``
matches, no valid depth) makes the policy output the **zero action** for that step, the same
rule as the Rust box sources' blind steps; the episode goes on, and ends only by the task's
own rules (car out of view or too close, or the horizon). Nothing raises.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from .. import _core
from ..errors import InvalidInputError
from .episodes import Step

try:  # the `cv` extra
    import cv2 as _cv2
except ImportError as e:  # pragma: no cover - the extra is installed in the project venv
    raise ImportError("vservo.baselines.opencv needs OpenCV: pip install 'vservo[cv]'") from e
#: OpenCV's bundled type stubs lack the contrib modules (trackers, xfeatures2d).
cv2: Any = _cv2

#: (points, goal points, depths, goal depths): normalized image coordinates (N, 2) and Z (N,).
Points = Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

TRACKERS = ("csrt", "kcf", "mil", "mosse", "medianflow")
DETECTORS = ("orb", "sift", "akaze")


def surf_available() -> bool:
    """Whether this OpenCV build implements SURF (opencv-contrib 5 wheels do not)."""
    try:
        cv2.xfeatures2d.SURF_create()
    except (AttributeError, cv2.error):
        return False
    return True


@dataclass
class SourceFrame:
    """What a source sees of one task at one step."""

    rgb: np.ndarray
    car_depth: float
    depth: Optional[Callable[[], np.ndarray]] = None


@dataclass
class SourceGoal:
    """The first frame of an episode: image, ground-truth box, car depth, mask, depth."""

    rgb: np.ndarray
    bbox: np.ndarray
    car_depth: float
    mask: Callable[[], np.ndarray]
    depth: Callable[[], np.ndarray]


class PointSource:
    """Image points for IBVS. Subclasses implement :meth:`reset` and :meth:`points`."""

    name = "points"

    def reset(self, goal: SourceGoal) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def points(self, frame: SourceFrame) -> Optional[Points]:  # pragma: no cover
        """The current points with their goal points and depths, or None when the car is
        lost (then the policy outputs the zero action)."""
        raise NotImplementedError


def _make_tracker(kind: str):
    if kind == "csrt":
        return cv2.TrackerCSRT_create()
    if kind == "kcf":
        return cv2.TrackerKCF_create()
    if kind == "mil":
        return cv2.TrackerMIL_create()
    if kind == "mosse":
        return cv2.legacy.TrackerMOSSE_create()
    if kind == "medianflow":
        return cv2.legacy.TrackerMedianFlow_create()
    raise InvalidInputError(f"unknown tracker {kind!r}; offered: {', '.join(TRACKERS)}")


def _box_corners_px(x: float, y: float, w: float, h: float) -> np.ndarray:
    """Corners of an OpenCV box (x, y, w, h) at its pixel edges, clockwise from the top left:
    the same convention as the ground-truth box source (outer edges of the box's pixels)."""
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], dtype=np.float64)


class TrackerSource(PointSource):
    """Corners of an OpenCV tracker's box, initialised with the first frame's ground-truth
    box. ``kind``: one of :data:`TRACKERS` (default ``"csrt"``)."""

    def __init__(self, kin: Any, kind: str = "csrt"):
        if kind not in TRACKERS:
            raise InvalidInputError(f"unknown tracker {kind!r}; offered: {', '.join(TRACKERS)}")
        self.kin = kin
        self.kind = kind
        self.name = f"tracker-{kind}"
        self._tracker: Any = None
        self._goal: Optional[np.ndarray] = None
        self._goal_depth = 0.0
        self._box: Tuple[int, int, int, int] = (0, 0, 0, 0)
        self._first = False
        #: Steps where the tracker reported a failure or a degenerate box.
        self.lost = 0

    def reset(self, goal: SourceGoal) -> None:
        self._tracker = None
        self._goal = None
        b = np.asarray(goal.bbox)
        if b.shape != (4,) or b[0] < 0:  # no car pixel in the goal image: blind episode
            return
        x, y, w, h = int(b[0]), int(b[1]), int(b[2] - b[0] + 1), int(b[3] - b[1] + 1)
        self._tracker = _make_tracker(self.kind)
        self._tracker.init(cv2.cvtColor(goal.rgb, cv2.COLOR_RGB2BGR), (x, y, w, h))
        self._goal = self.kin.pixels_to_normalized(_box_corners_px(x, y, w, h))
        self._goal_depth = float(goal.car_depth)
        self._box = (x, y, w, h)
        self._first = True

    def points(self, frame: SourceFrame) -> Optional[Points]:
        if self._tracker is None or self._goal is None:
            return None
        if self._first:  # the first frame is the goal frame: the initial box
            self._first = False
            box = self._box
        else:
            ok, box = self._tracker.update(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
            if not ok:
                self.lost += 1
                return None
        x, y, w, h = (float(v) for v in box)
        z = float(frame.car_depth)
        if not (w > 0 and h > 0 and np.isfinite([x, y, w, h]).all() and np.isfinite(z) and z > 0):
            self.lost += 1
            return None
        pts = self.kin.pixels_to_normalized(_box_corners_px(x, y, w, h))
        return pts, self._goal, np.full(4, z), np.full(4, self._goal_depth)


def _make_detector(kind: str, params: Dict[str, Any]):
    if kind == "orb":
        return cv2.ORB_create(**params), cv2.NORM_HAMMING
    if kind == "sift":
        return cv2.SIFT_create(**params), cv2.NORM_L2
    if kind == "akaze":
        return cv2.xfeatures2d.AKAZE_create(**params), cv2.NORM_HAMMING
    raise InvalidInputError(f"unknown detector {kind!r}; offered: {', '.join(DETECTORS)}")


#: Detector settings: OpenCV's defaults for all three (extra keyword arguments of the
#: ``*_create`` functions go here).
DETECTOR_PARAMS: Dict[str, Dict[str, Any]] = {"orb": {}, "sift": {}, "akaze": {}}


def _depth_at(depth: np.ndarray, pts_px: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    u = np.clip(np.floor(pts_px[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.floor(pts_px[:, 1]).astype(np.int64), 0, h - 1)
    return depth[v, u].astype(np.float64)


class KeypointSource(PointSource):
    """Keypoints of the car in the goal image matched in each frame.

    ``kind``: ``"orb"``, ``"sift"`` or ``"akaze"``; ``ratio``: Lowe's ratio test (a match is
    kept when its distance is below ``ratio`` times the second best's); ``min_matches``: fewer
    matches than this count as losing the car."""

    def __init__(self, kin: Any, kind: str = "orb", ratio: float = 0.8, min_matches: int = 3,
                 params: Optional[Dict[str, Any]] = None):
        if kind not in DETECTORS:
            raise InvalidInputError(f"unknown detector {kind!r}; offered: {', '.join(DETECTORS)}")
        if not 0 < ratio <= 1:
            raise InvalidInputError(f"ratio must be in (0, 1], got {ratio}")
        if min_matches < 1:
            raise InvalidInputError(f"min_matches must be >= 1, got {min_matches}")
        self.kin = kin
        self.kind = kind
        self.name = f"keypoints-{kind}"
        self.ratio = ratio
        self.min_matches = min_matches
        self._det, norm = _make_detector(kind, dict(DETECTOR_PARAMS[kind], **(params or {})))
        self._matcher = cv2.BFMatcher(norm)
        self._goal_desc: Optional[np.ndarray] = None
        self._goal_pts: Optional[np.ndarray] = None
        self._goal_z: Optional[np.ndarray] = None
        #: Steps with too few matches.
        self.lost = 0
        #: Matches used, summed over steps (for the mean per step).
        self.matches = 0
        #: Goal keypoints of the current episode.
        self.goal_keypoints = 0

    def reset(self, goal: SourceGoal) -> None:
        self._goal_desc = None
        gray = cv2.cvtColor(goal.rgb, cv2.COLOR_RGB2GRAY)
        mask = (np.asarray(goal.mask()) > 0).astype(np.uint8)
        self.goal_keypoints = 0
        if not mask.any():
            return
        kp, desc = self._det.detectAndCompute(gray, mask)
        if desc is None or len(kp) == 0:
            return
        px = np.array([k.pt for k in kp], dtype=np.float64)
        z = _depth_at(goal.depth(), px)
        keep = np.isfinite(z) & (z > 0)
        if not keep.any():
            return
        self._goal_desc = desc[keep]
        self._goal_pts = self.kin.pixels_to_normalized(np.ascontiguousarray(px[keep]))
        self._goal_z = z[keep]
        self.goal_keypoints = int(keep.sum())

    def points(self, frame: SourceFrame) -> Optional[Points]:
        goal_pts, goal_z = self._goal_pts, self._goal_z
        if self._goal_desc is None or goal_pts is None or goal_z is None or frame.depth is None:
            self.lost += 1
            return None
        gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        kp, desc = self._det.detectAndCompute(gray, None)
        if desc is None or len(kp) < 2:
            self.lost += 1
            return None
        pairs = self._matcher.knnMatch(self._goal_desc, desc, k=2)
        gi: List[int] = []
        ci: List[int] = []
        for m in pairs:
            if len(m) == 2 and m[0].distance < self.ratio * m[1].distance:
                gi.append(m[0].queryIdx)
                ci.append(m[0].trainIdx)
        if len(gi) < self.min_matches:
            self.lost += 1
            return None
        px = np.array([kp[i].pt for i in ci], dtype=np.float64)
        z = _depth_at(frame.depth(), px)
        keep = np.isfinite(z) & (z > 0)
        if int(keep.sum()) < self.min_matches:
            self.lost += 1
            return None
        g = np.asarray(gi)[keep]
        self.matches += int(keep.sum())
        pts = self.kin.pixels_to_normalized(np.ascontiguousarray(px[keep]))
        return (pts, np.ascontiguousarray(goal_pts[g]), np.ascontiguousarray(z[keep]),
                np.ascontiguousarray(goal_z[g]))


def _row(get: Callable[[], np.ndarray], i: int) -> np.ndarray:
    """Row ``i`` of a per-task array fetched (once per step) on first use."""
    return get()[i]


@dataclass
class IbvsCounters:
    """Steps of an IBVS policy: all, blind (source lost the car: zero action), clipped."""

    steps: int = 0
    blind: int = 0
    clipped: int = 0


class IbvsPolicy:
    """The IBVS law on a point source, for a batch of tasks (a :class:`BatchPolicy`).

    ``make_source(kin)`` builds one source per task; ``gain``: the law's gain, or None to read
    each episode's gain from its :attr:`Episode.tag` (a gain search in one batch);
    ``interaction``: where the interaction matrix is evaluated ("mean", the Rust baselines'
    default, "current" or "desired")."""

    def __init__(self, make_source: Callable[[Any], PointSource], gain: Optional[float] = None,
                 interaction: str = "mean", task: Optional[Dict[str, Any]] = None):
        self.kin = _core.QuadKinematics(task)
        self.make_source = make_source
        self.gain = gain
        self.interaction = interaction
        self.sources: List[PointSource] = []
        self.counters = IbvsCounters()

    def _gain(self, tag: Any) -> float:
        g = self.gain if self.gain is not None else tag
        if g is None:
            raise InvalidInputError("IbvsPolicy without a gain needs each episode's tag = gain")
        return float(g)

    def act(self, step: Step) -> np.ndarray:
        n = step.n
        while len(self.sources) < n:
            self.sources.append(self.make_source(self.kin))
        out = np.zeros((n, 4), dtype=np.float32)
        cam = step.truth["car_in_camera"]
        goal_cam = step.truth["goal_in_camera"]
        for j in np.flatnonzero(step.active):
            i = int(j)
            src = self.sources[i]
            if step.fresh[i]:
                src.reset(SourceGoal(
                    rgb=step.goals[i], bbox=step.truth["bbox"][i],
                    car_depth=float(goal_cam[i][2]),
                    mask=functools.partial(_row, step.goal_masks, i),
                    depth=functools.partial(_row, step.goal_depths, i)))
            pts = src.points(SourceFrame(rgb=step.images[i], car_depth=float(cam[i][2]),
                                         depth=functools.partial(_row, step.depths, i)))
            self.counters.steps += 1
            if pts is None:
                self.counters.blind += 1
                continue
            u, unclipped, _err = self.kin.ibvs_action(*pts, self._gain(step.tags[i]),
                                                      self.interaction)
            if not np.array_equal(u, unclipped):
                self.counters.clipped += 1
            out[i] = u
        return out


def tracker_policy(kind: str = "csrt", gain: Optional[float] = None,
                   task: Optional[Dict[str, Any]] = None) -> IbvsPolicy:
    """IBVS on the corners of an OpenCV tracker's box."""
    return IbvsPolicy(lambda kin: TrackerSource(kin, kind), gain, task=task)


def keypoint_policy(kind: str = "orb", gain: Optional[float] = None,
                    task: Optional[Dict[str, Any]] = None, **kw: Any) -> IbvsPolicy:
    """IBVS on keypoints matched to the goal image's car keypoints."""
    return IbvsPolicy(lambda kin: KeypointSource(kin, kind, **kw), gain, task=task)
