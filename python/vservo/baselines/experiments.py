"""The baseline experiments and their run directories (issue 9): the OpenCV IBVS table, the
TRPO table and the sample-efficiency figure, in the shape of the main table (mean ± standard
error of the test cost over the 100 fixed test trajectories, train and novel cars, with the
gain or the training trajectories used). The command line is :mod:`vservo.baselines.__main__`.
"""

from __future__ import annotations

import json
import os
import platform
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import _core
from ..errors import InvalidInputError
from . import episodes as ep


def gain_grid(lo: float = 0.05, hi: float = 2.0, step: float = 0.05) -> List[float]:
    """``lo, lo + step, ..., hi`` (0.05:2.0:0.05 gives the protocol's 40 gains): the Rust
    baselines' grid (vs_baselines::gain_grid)."""
    return _core.gain_grid(float(lo), float(hi), float(step))


#: The OpenCV table's budgets: gain grid and test trajectories per car set. "full" is the
#: protocol (SPEC 6: 40 gains, as the Rust baselines use; 100 + 100 test trajectories), about
#: two hours of CSRT alone here (it runs at ~19 steps/s); "small" (5 gains, 20 + 20) is the
#: budget of the README's table (14 minutes).
OPENCV_BUDGETS: Dict[str, Dict[str, Any]] = {
    "small": {"gains": "0.25,0.5,1.0,1.5,2.0", "n_test": 20},
    "full": {"gains": "0.05:2.0:0.05", "n_test": 100},
}


def parse_gains(s: str) -> List[float]:
    """``lo:hi:step`` or ``g1,g2,...`` (vs_baselines::parse_gains)."""
    return _core.parse_gains(s)


def _stats(costs: Sequence[float]) -> Dict[str, Any]:
    m, s = ep.mean_stderr(costs)
    return {"mean": m, "stderr": s, "costs": [float(c) for c in costs]}


def _write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _read_json(path: str) -> Optional[Dict[str, Any]]:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return None


def _machine() -> Dict[str, Any]:
    import cv2  # noqa: F401  (version only)

    d: Dict[str, Any] = {"cpus": os.cpu_count(), "python": platform.python_version()}
    try:
        d["load_average_at_start"] = os.getloadavg()
    except OSError:
        pass
    return d


def fmt(s: Dict[str, Any], digits: int = 2) -> str:
    """``mean ± s.e.``"""
    return f"{s['mean']:.{digits}f} ± {s['stderr']:.{digits}f}"


# ---------------------------------------------------------------------------------------------
# OpenCV IBVS.


class ZeroPolicy:
    """u = 0: the reference row."""

    def act(self, step: ep.Step) -> np.ndarray:
        return np.zeros((step.n, 4), np.float32)


def opencv_sources() -> Dict[str, Tuple[str, Callable[..., Any]]]:
    """id -> (row label, factory(gain, task) -> IbvsPolicy)."""
    from . import opencv as ocv

    return {
        "csrt": ("IBVS: corners of bounding box from CSRT tracker (OpenCV; C-COT's row)",
                 lambda g, task: ocv.tracker_policy("csrt", g, task)),
        "kcf": ("IBVS: corners of bounding box from KCF tracker (OpenCV)",
                lambda g, task: ocv.tracker_policy("kcf", g, task)),
        "sift": ("IBVS: SIFT feature points", lambda g, task: ocv.keypoint_policy("sift", g, task)),
        "akaze": ("IBVS: AKAZE feature points (SURF's row: SURF is not built in OpenCV 5)",
                  lambda g, task: ocv.keypoint_policy("akaze", g, task)),
        "orb": ("IBVS: ORB feature points", lambda g, task: ocv.keypoint_policy("orb", g, task)),
    }


def _counters(pol: Any) -> Dict[str, Any]:
    c = getattr(pol, "counters", None)
    if c is None:
        return {"steps": 0, "blind": 0, "clipped": 0}
    return {"steps": c.steps, "blind": c.blind, "clipped": c.clipped}


def policy_rate(make: Callable[[], Any], task: Optional[Dict[str, Any]] = None,
                episodes: int = 1) -> Dict[str, float]:
    """Steps per second of a policy on one task (batch 1), features included, simulator
    excluded, over the first ``episodes`` validation episodes; and of the whole loop."""
    r = ep.run_episodes(make(), ep.validation_episodes()[:episodes], n_envs=1, task=task)
    return {"policy_steps_per_s": r.policy_rate, "loop_steps_per_s": r.loop_rate,
            "steps": r.steps}


def run_opencv(out: str, sources: Sequence[str], gains: Sequence[float], n_test: int = 100,
               n_envs: int = 16, task: Optional[Dict[str, Any]] = None,
               progress: bool = True) -> Dict[str, Any]:
    """Gain selection on the 10 validation trajectories (the Rust baselines' batch and
    selection) and test on ``n_test`` trajectories of each car set, for each OpenCV point
    source; writes ``out/results.json`` (resumable: a source already there with the same gains
    and n_test is kept) and ``out/results.md``."""
    import cv2

    from .opencv import surf_available

    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "results.json")
    known = opencv_sources()
    bad = [s for s in sources if s not in known]
    if bad:
        raise InvalidInputError(f"unknown sources {bad}; offered: {', '.join(known)}")
    res = _read_json(path) or {}
    if res.get("gains") != list(gains) or res.get("n_test") != n_test:
        res = {}
    res.update({"gains": list(gains), "n_test": n_test, "n_envs": n_envs, "task": task,
                "opencv": cv2.__version__, "surf_available": surf_available(),
                "machine": res.get("machine") or _machine()})
    rows = res.setdefault("rows", {})
    if "zero" not in rows:
        t0 = time.perf_counter()
        row: Dict[str, Any] = {"label": "zero action", "gain": None}
        for cs in ep.CAR_SETS:
            r = ep.run_episodes(ZeroPolicy(), ep.test_episodes(cs, n_test), n_envs, task)
            row[cs] = _stats(r.costs)
            row[f"failures_{cs}"] = r.failures
        row["seconds"] = time.perf_counter() - t0
        rows["zero"] = row
        _write_json(path, res)
    for sid in sources:
        if sid in rows:
            if progress:
                print(f"[opencv] {sid}: kept from {path}", flush=True)
            continue
        label, make = known[sid]
        t0 = time.perf_counter()
        # The Rust gain search's batch and selection (vs_baselines::gain_search_batch,
        # select_gain_by_costs): every gain on the validation episodes, the lowest mean wins.
        batch = [ep.Episode(cs, seed, tag=g) for g, cs, seed in _core.gain_search_batch(gains)]
        pol = make(None, task)
        r = ep.run_episodes(pol, batch, n_envs, task)
        search = _core.select_gain(list(gains), [float(c) for c in r.costs])
        points = [{"gain": p["gain"], **p["validation"]} for p in search["points"]]
        best = search["best"]
        gain = points[best]["gain"]
        search_s = time.perf_counter() - t0
        if progress:
            print(f"[opencv] {sid}: gain {gain} (validation {fmt(points[best])}), search "
                  f"{search_s:.0f} s", flush=True)
        row = {"label": label, "gain": gain, "validation": points[best], "search": points,
               "search_seconds": search_s, "search_counters": _counters(pol)}
        loop = []
        for cs in ep.CAR_SETS:
            pol = make(gain, task)
            r = ep.run_episodes(pol, ep.test_episodes(cs, n_test), n_envs, task)
            row[cs] = _stats(r.costs)
            row[f"failures_{cs}"] = r.failures
            row[f"counters_{cs}"] = _counters(pol)
            loop.append(r.loop_rate)
            if progress:
                print(f"[opencv] {sid}: {cs} cars {fmt(row[cs])}", flush=True)
        row["loop_steps_per_s"] = float(np.mean(loop))
        row["rate"] = policy_rate(lambda: make(gain, task), task)
        row["seconds"] = time.perf_counter() - t0
        rows[sid] = row
        _write_json(path, res)
    order = ["zero"] + [s for s in known if s in rows]
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write(opencv_markdown(res, order))
    return res


def opencv_markdown(res: Dict[str, Any], order: Sequence[str]) -> str:
    """The OpenCV IBVS table in the shape of the Rust classical table."""
    rows = res["rows"]
    lines = [
        "### Classical IBVS on OpenCV point sources (Python: `python -m vservo.baselines opencv`)",
        "",
        "| method | (gain) | validation (train cars) | train cars | novel cars | policy steps/s "
        "(1 task) | loop steps/s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for sid in order:
        r = rows[sid]
        g = f"({r['gain']:.2f})" if r.get("gain") is not None else "—"
        v = fmt(r["validation"]) if "validation" in r else "—"
        rate = r.get("rate", {})
        pr = f"{rate['policy_steps_per_s']:.0f}" if rate else "—"
        lr = f"{r['loop_steps_per_s']:.0f}" if "loop_steps_per_s" in r else "—"
        lines.append(f"| {r['label']} | {g} | {v} | {fmt(r['train'])} | {fmt(r['novel'])} | "
                     f"{pr} | {lr} |")
    lines += [
        "",
        f"Cells: mean ± standard error of the trajectory cost over {res['n_test']} test "
        "trajectories per car set (seeds 1000000.., the same initial states for both sets). The "
        f"gain (in parentheses) is the one of {len(res['gains'])} gains in "
        f"[{min(res['gains'])}, {max(res['gains'])}] with the lowest mean cost on the 10 "
        "validation trajectories (train cars). Policy steps/s: the source (tracker update or "
        "keypoint detection and matching on the 128x128 image) and the Rust IBVS law, one task, "
        "one thread of Python; loop steps/s: the whole loop with "
        f"{res['n_envs']} tasks (simulation, batched rendering, sources one after the other).",
        "",
        "| method | failures (train / novel) | blind steps | clipped steps |",
        "| --- | ---: | ---: | ---: |",
    ]
    for sid in order:
        r = rows[sid]
        c = [r.get(f"counters_{cs}") for cs in ep.CAR_SETS]
        if c[0] is None:
            blind = clipped = "—"
        else:
            steps = sum(x["steps"] for x in c)
            blind = f"{100 * sum(x['blind'] for x in c) / max(steps, 1):.1f}%"
            clipped = f"{100 * sum(x['clipped'] for x in c) / max(steps, 1):.1f}%"
        lines.append(f"| {r['label']} | {r['failures_train']} / {r['failures_novel']} | {blind} "
                     f"| {clipped} |")
    lines += [
        "",
        "Failures: test episodes the task ended early (car closer than 4 m or out of view; the "
        "terminating cost is multiplied by T - t + 1). Blind: steps where the source lost the "
        "car (tracker failure or degenerate box; fewer than 3 keypoint matches after Lowe's "
        "ratio test 0.8): the policy outputs the zero action and the episode goes on. "
        "Clipped: steps whose action left the box [-1, 1]^4. Box corners get the car origin's "
        "ground-truth depth (goal: Z*), keypoints the depth buffer at their pixel (goal: the "
        "goal frame's); the goal keypoints are those on the goal image's instance mask; "
        "interaction matrix: mean of current and goal (as the Rust baselines). "
        f"OpenCV {res['opencv']}; SURF available: {res['surf_available']}.",
        "",
        "Wall time per source (gain search + test + rate): "
        + ", ".join(f"{sid} {rows[sid]['seconds']:.0f} s" for sid in order) + ".",
        "",
    ]
    return "\n".join(lines)
