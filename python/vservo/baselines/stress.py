"""IBVS on OpenCV trackers on the stress conditions (issue 36): the columns ``ibvs-kcf`` and
``ibvs-csrt`` of a run's stress report (``fqi stress RUN_DIR``, :func:`vservo.stress`).

Everything but the flying is Rust's: the conditions and the run's task under each of them,
the episodes (the first n test episodes of each car set, the Rust cells'), which cells are
already in ``RUN_DIR/stress.json`` (:func:`vservo._core.stress_plan`), the cell statistics
and the one report writer (:func:`vservo._core.stress_add_cells`). Here, each missing cell
is flown with the OpenCV tracker policy of :mod:`vservo.baselines.opencv` and merged into
the report as soon as it is done, so an interrupted run resumes cell by cell.

The gains are the ones the OpenCV table selected on validation (docs/results.md: 1.50 for
CSRT and for KCF). An episode "keeps the car" when it ends at the horizon (as the Rust
ground-truth IBVS column counts it).
"""

from __future__ import annotations

import functools
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence

from .. import _core
from ..errors import InvalidInputError
from . import episodes as ep

#: Tracker -> the IBVS gain selected on the 10 validation trajectories (docs/results.md,
#: "Baselines: IBVS on OpenCV point sources").
TRACKER_GAINS: Dict[str, float] = {"kcf": 1.50, "csrt": 1.50}


def method_name(tracker: str) -> str:
    """The report's column of a tracker: ``ibvs-<tracker>``."""
    return f"ibvs-{tracker}"


class _Bar:
    """Progress on stderr: on a terminal a one-line bar (episodes done of the total, seconds
    per episode) redrawn at most 5 times a second; otherwise one line per cell."""

    def __init__(self, label: str, total: int, show: bool):
        self.label, self.total, self.show = label, total, show
        self.tty = show and sys.stderr.isatty()
        self.done = 0
        self.t0 = time.perf_counter()
        self.drawn = 0.0
        self.what = ""

    def _per(self) -> float:
        return (time.perf_counter() - self.t0) / self.done if self.done else float("nan")

    def update(self, done_in_cell: int, base: int) -> None:
        self.done = base + done_in_cell
        now = time.perf_counter()
        if not self.tty or now - self.drawn < 0.2:
            return
        self.drawn = now
        width = 30
        k = int(width * self.done / max(self.total, 1))
        sys.stderr.write(f"\r[{self.label}] [{'#' * k}{'.' * (width - k)}] {self.done}/"
                         f"{self.total} episodes, {self.what}, {self._per():.2f} s/episode   ")
        sys.stderr.flush()

    def cell_done(self, seconds: float, n: int) -> None:
        if self.show and not self.tty:
            print(f"[{self.label}] {self.what}: {n} episodes in {seconds:.1f} s "
                  f"({self.done}/{self.total} episodes)", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def run_tracker_stress(run_dir: str, trackers: Sequence[str] = ("kcf", "csrt"),
                       n_test: int = 100, n_tests: Optional[Mapping[str, int]] = None,
                       conditions: Optional[Sequence[str]] = None,
                       gains: Optional[Mapping[str, float]] = None, n_envs: int = 16,
                       progress: bool = True) -> Dict[str, Any]:
    """Fly IBVS on each tracker's box on the stress conditions of the run in ``run_dir``
    (``conditions``: names, None: all) and merge the cells into ``RUN_DIR/stress.json`` /
    ``stress.md``. ``n_test``: test episodes per car set, ``n_tests`` per tracker (e.g.
    ``{"csrt": 10}``: CSRT runs at ~19 steps/s); ``gains``: per tracker (default
    :data:`TRACKER_GAINS`). Cells already there with the same n and gain are kept.

    Returns ``{"report": the merged report, "timing": [{method, condition, cars, n,
    seconds, seconds_per_episode}] of the cells flown}``."""
    from .opencv import TRACKERS, tracker_policy

    trackers = list(trackers)
    if not trackers:
        raise InvalidInputError("no trackers given")
    bad = [t for t in trackers if t not in TRACKERS]
    if bad:
        raise InvalidInputError(f"unknown trackers {bad}; offered: {', '.join(TRACKERS)}")
    n_tests = dict(n_tests or {})
    gains = dict(TRACKER_GAINS, **(gains or {}))
    for t in trackers:
        if t not in gains:
            raise InvalidInputError(f"no gain for tracker {t!r}: give gains={{{t!r}: ...}}")
    if n_envs < 1:
        raise InvalidInputError(f"n_envs must be >= 1, got {n_envs}")
    conds = list(conditions) if conditions else None
    # Every plan first: a bad condition name or n fails before anything flies.
    plans = [(t, _core.stress_plan(run_dir, method_name(t), int(n_tests.get(t, n_test)),
                                   float(gains[t]), conds)) for t in trackers]
    report = _core.stress_report(run_dir)
    timing: List[Dict[str, Any]] = []
    for t, plan in plans:
        method, n, gain = plan["method"], plan["n_test"], plan["gain"]
        episodes = {cs: [ep.Episode(e["car_set"], int(e["seed"])) for e in plan["episodes"]
                         if e["car_set"] == cs] for cs in ep.CAR_SETS}
        todo = [(c, cs) for c in plan["conditions"] for cs in c["todo"]]
        kept = sum(len(ep.CAR_SETS) - len(c["todo"]) for c in plan["conditions"])
        if progress:
            print(f"[stress] {method} (gain {gain}, n = {n}): {len(todo)} cells to fly, "
                  f"{kept} kept from stress.json", file=sys.stderr, flush=True)
        bar = _Bar(method, len(todo) * n, progress)
        for k, (c, cs) in enumerate(todo):
            bar.what = f"{c['name']}/{cs}"
            base = k * n
            t0 = time.perf_counter()
            r = ep.run_episodes(tracker_policy(t, gain, task=c["task"]), episodes[cs],
                                n_envs=n_envs, task=c["task"],
                                on_step=functools.partial(bar.update, base=base))
            seconds = time.perf_counter() - t0
            bar.update(n, base)
            bar.cell_done(seconds, n)
            outcomes = [{"cost": float(x.cost), "steps": int(x.steps),
                         "kept": x.termination == "horizon"} for x in r.results]
            report = _core.stress_add_cells(run_dir, [{
                "condition": c["name"], "cars": cs, "method": method, "gain": gain,
                "outcomes": outcomes}])
            timing.append({"method": method, "condition": c["name"], "cars": cs, "n": n,
                           "seconds": seconds, "seconds_per_episode": seconds / n,
                           "steps": r.steps, "loop_steps_per_s": r.loop_rate})
        bar.close()
    if report is None:  # nothing flown and no report yet: write the (empty) one
        report = _core.stress_add_cells(run_dir, [])
    return {"report": report, "timing": timing}
