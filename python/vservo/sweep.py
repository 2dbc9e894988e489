"""Sweeps that outgrow one machine: a grid of pipeline runs as Ray tasks (the ``ray`` extra).

This module is only the Ray scheduler of the project's one sweep engine
(``vs_experiment::sweep``, which ``fqi sweep GRID.toml`` runs sequentially): the grid file is
expanded, finished cells are recognised and the merged tables are written in Rust, so both
lay out a sweep directory the same way (``DIR/cells/<cell>/``) and either resumes the other's.

``python -m vservo.sweep GRID.toml --out DIR [--address ray://host:10001 | auto] [--budget NAME]``

A grid file (see ``sweeps/table1.toml``)::

    [sweep]
    name = "table1"
    cpus_per_cell = 2            # Ray num_cpus of each task; the Rust side uses that many threads
    memory_gb = 4                # Ray memory of each task (a table {default = 4, "<features>" = 12} too)

    [base]                       # RunConfig overrides shared by every cell (config.toml's shape)
    methods = ["unweighted", "fqi"]

    [grid]                       # axes: the cartesian product gives the cells
    features = ["pixels", "efficientnet-lite0:block3"]
    dynamics = ["locally_connected"]
    seed = [0]

    [budgets.small]              # overrides chosen with --budget small (merged over [base])
    n_test = 20

An axis is a RunConfig key (``features``, ``dynamics``, ``n_f``, ``methods``) or ``seed``
(sets every seed as ``fqi --seed`` does) or a dotted key (``train.iterations``). Both car sets
are evaluated inside every cell.

Shared artifacts are built once per key before the cells that need them: the data sets'
images, their features per extractor, the dynamics models, each in the content-addressed
cache (``DIR/cache`` unless ``--cache``: it must be on storage every node sees), as Ray tasks
in three waves (data, features, models); cells then find them and only learn and evaluate.
A cell that fails is retried once, reported with its error, and the rest go on. A sweep that
is interrupted resumes: finished cells (``DIR/cells/<cell>/results.json`` with the same config)
are skipped. ``DIR/results.md`` and ``DIR/results.csv`` hold the merged table;
``DIR/sweep.json`` every cell's status and which artifacts each wave built.

A grid with ``kind = "classical"`` in ``[sweep]`` (see ``sweeps/ibvs.toml``) runs the classical
IBVS/PBVS baselines instead (:func:`vservo.run_classical`, ``baselines classical``): ``[base]``,
the budgets and the axes are ClassicalConfig keys (``gains`` a list or "lo:hi:step",
``n_test``, ``parallel``, ``interaction``, ``task.car_speed``, ...), and the axis ``variant``
gives each cell one variant (``variants = [it]``). There are no shared artifacts: each cell
selects its gains and evaluates on its own. ``DIR/results.md`` is then one table (method,
chosen gain, validation cost, train and novel cars); reporting, retries and resume are as above.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

#: Grid kinds: cells of the learning pipeline, or of the classical baselines.
KINDS = ("pipeline", "classical")


@dataclass
class Cell:
    """One run of the pipeline (or of the classical baselines): its name, full config
    overrides and its point of the grid (axis -> value)."""

    name: str
    config: Dict[str, Any]
    point: Dict[str, Any] = field(default_factory=dict)
    label: str = ""
    status: str = "pending"
    error: Optional[str] = None
    attempts: int = 0
    seconds: Optional[float] = None


@dataclass
class Grid:
    name: str
    cpus_per_cell: int
    memory_gb: Dict[str, float]
    cells: List[Cell] = field(default_factory=list)
    kind: str = "pipeline"
    #: The expanded grid as Rust gave it (handed back to merge the tables).
    raw: Dict[str, Any] = field(default_factory=dict)


def load_grid(path: str, budget: Optional[str] = None) -> Grid:
    """Expand a grid file into cells (see the module docs), in Rust
    (``vs_experiment::sweep::Grid``, the expansion ``fqi sweep`` uses)."""
    from . import _core

    g = _core.sweep_grid(path, budget)
    grid = Grid(name=g["name"], cpus_per_cell=int(g["cpus_per_cell"]),
                memory_gb={k: float(v) for k, v in g["memory_gb"].items()}, kind=g["kind"])
    grid.raw = g
    for c in g["cells"]:
        grid.cells.append(Cell(name=c["name"], config=c["overrides"],
                               point={k: v for k, v in c["point"]}, label=c["label"]))
    return grid


def _artifact_key(cfg: Dict[str, Any], stage: str) -> str:
    """Which shared artifact of ``stage`` a cell needs: the Rust cache's content key
    (``vs_experiment::pipeline::cache_keys``); cells with one key share one build task."""
    from . import _core

    return _core.sweep_artifact_key(cfg, stage)


def _done(cell_dir: str, cfg: Dict[str, Any], kind: str = "pipeline") -> bool:
    """Whether a finished results.json holds this config (resume): the engine's own check
    (the run's whole config, as ``fqi sweep`` decides; a classical cell's ClassicalConfig)."""
    from . import _core

    return _core.sweep_cell_done(cell_dir, cfg, kind)


def _memory_bytes(grid: Grid, cfg: Dict[str, Any]) -> int:
    """Ray memory of a cell: its features' entry of ``memory_gb`` (a cell that names none
    runs the base config's, the main job's features), else the default."""
    from . import _core

    features = cfg.get("features") or _core.default_params()["config"]["features"]
    gb = grid.memory_gb.get(features, grid.memory_gb["default"])
    return int(gb * 2**30)


def _run_cell(cfg: Dict[str, Any], out: str, cache: str, threads: int) -> Dict[str, Any]:
    import vservo

    t = time.time()
    res = vservo.run_pipeline(cfg, out=out, cache=cache, progress=False, threads=threads)
    with open(os.path.join(out, "sweep-config.json"), "w") as f:
        json.dump(cfg, f, sort_keys=True)
    return {"seconds": time.time() - t, "results": res}


def _run_classical_cell(cfg: Dict[str, Any], out: str, threads: int) -> Dict[str, Any]:
    import vservo

    t = time.time()
    res = vservo.run_classical(cfg, out=out, progress=False, threads=threads)
    with open(os.path.join(out, "sweep-config.json"), "w") as f:
        json.dump(cfg, f, sort_keys=True)
    return {"seconds": time.time() - t, "results": res}


def _prepare(cfg: Dict[str, Any], cache: str, stage: str, threads: int) -> Dict[str, Any]:
    import vservo

    return vservo.prepare_artifacts(cfg, cache, stage, progress=False, threads=threads)


def _write_results(grid: Grid, out: str, seconds: float = 0.0) -> None:
    """The merged tables of ``grid``'s kind, by the engine (``vs_experiment::sweep::merge_dir``
    as ``fqi sweep`` writes them; classical cells ``vs_baselines::merge_classical``)."""
    from . import _core

    _core.sweep_merge(out, grid.raw, seconds)


def _fmt_eta(s: float) -> str:
    return f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def run_sweep(grid: Grid, out: str, cache: Optional[str] = None, address: Optional[str] = None,
              local_cpus: Optional[int] = None, log=print) -> Dict[str, Any]:
    """Run every unfinished cell of ``grid`` on Ray; returns the sweep summary (also written
    to ``DIR/sweep.json``)."""
    import ray

    out = os.path.abspath(out)
    cache = os.path.abspath(cache or os.path.join(out, "cache"))
    os.makedirs(os.path.join(out, "cells"), exist_ok=True)
    t0 = time.time()
    if address is not None:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    else:
        ray.init(num_cpus=local_cpus or os.cpu_count(), ignore_reinit_error=True,
                 log_to_driver=False, include_dashboard=False)
    try:
        todo = [c for c in grid.cells
                if not _done(os.path.join(out, "cells", c.name), c.config, grid.kind)]
        for c in grid.cells:
            if c not in todo:
                c.status = "done (resumed)"
        log(f"sweep {grid.name}: {len(grid.cells)} cells, {len(grid.cells) - len(todo)} already done")
        cpus = grid.cpus_per_cell
        # Waves of shared artifacts: each key built by one task, every wave after the last.
        builds: Dict[str, List[str]] = {}
        prepare = ray.remote(_prepare)
        # Classical cells share nothing: no waves.
        stages = ("data", "features", "model") if grid.kind == "pipeline" else ()
        for stage in stages:
            firsts: Dict[str, Cell] = {}
            for c in todo:
                firsts.setdefault(_artifact_key(c.config, stage), c)
            refs = {
                prepare.options(num_cpus=cpus, memory=_memory_bytes(grid, c.config),
                                max_retries=1, retry_exceptions=True)
                .remote(c.config, cache, stage, cpus): c
                for c in firsts.values()
            }
            for ref, c in refs.items():
                try:
                    r = ray.get(ref)
                    for what in r["built"]:
                        builds.setdefault(what, []).append(c.name)
                except Exception as e:  # noqa: BLE001 - reported per cell, the sweep goes on
                    c.status, c.error = "failed", f"building {stage}: {_short(e)}"
            log(f"sweep: {stage} artifacts ready ({len(refs)} keys)")
        run_cell = ray.remote(_run_cell if grid.kind == "pipeline" else _run_classical_cell)
        pending: Dict[Any, Cell] = {}
        for c in todo:
            if c.status == "failed":
                continue
            c.attempts = 1
            cell_dir = os.path.join(out, "cells", c.name)
            args = (c.config, cell_dir, cache, cpus) if grid.kind == "pipeline" else (c.config, cell_dir, cpus)
            ref = run_cell.options(num_cpus=cpus, memory=_memory_bytes(grid, c.config),
                                   max_retries=1, retry_exceptions=True).remote(*args)
            pending[ref] = c
            c.status = "running"
        durations: List[float] = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=30)
            for ref in ready:
                c = pending.pop(ref)
                try:
                    r = ray.get(ref)
                    c.status, c.seconds = "done", r["seconds"]
                    durations.append(r["seconds"])
                except Exception as e:  # noqa: BLE001
                    c.status, c.error, c.attempts = "failed", _short(e), 2
            done = sum(c.status.startswith("done") for c in grid.cells)
            failed = sum(c.status == "failed" for c in grid.cells)
            running = len(pending)
            eta = ""
            if durations and running:
                par = max(1, int(ray.cluster_resources().get("CPU", 1)) // cpus)
                eta = f", ETA {_fmt_eta(sum(durations) / len(durations) * running / par)}"
            log(f"sweep: {done} done, {running} running, {failed} failed{eta}")
            _write_results(grid, out, time.time() - t0)
    finally:
        ray.shutdown()
    _write_results(grid, out, time.time() - t0)
    summary = {
        "name": grid.name,
        "kind": grid.kind,
        "seconds": time.time() - t0,
        "cells": [{"name": c.name, "status": c.status, "error": c.error, "attempts": c.attempts,
                   "seconds": c.seconds, "config": c.config} for c in grid.cells],
        "builds": builds,
    }
    with open(os.path.join(out, "sweep.json"), "w") as f:
        json.dump(summary, f, indent=2)
    for c in grid.cells:
        if c.status == "failed":
            log(f"sweep: cell {c.name} failed after {c.attempts} attempts: {c.error}")
    return summary


def _short(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    # Ray wraps task errors; keep the original exception's last line.
    return next((l for l in reversed(text) if l.strip()), type(e).__name__)[:500]


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vservo.sweep", description=__doc__.splitlines()[0])
    p.add_argument("grid", help="grid file (TOML), e.g. sweeps/table1.toml")
    p.add_argument("--out", required=True, help="sweep directory")
    p.add_argument("--address", default=None,
                   help="Ray cluster (ray://host:10001 or auto); default: a local Ray with this machine's cores")
    p.add_argument("--cache", default=None, help="artifact cache (default: OUT/cache; shared storage on a cluster)")
    p.add_argument("--budget", default=None, help="a [budgets.NAME] table of the grid file")
    p.add_argument("--cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    a = p.parse_args(argv)
    try:
        grid = load_grid(a.grid, a.budget)
    except (OSError, ValueError) as e:
        print(f"vservo.sweep: {e}", file=sys.stderr)
        return 2
    s = run_sweep(grid, a.out, a.cache, a.address, a.cpus)
    with open(os.path.join(a.out, "results.md")) as f:
        print(f.read())
    failed = [c for c in s["cells"] if c["status"] == "failed"]
    print(f"sweep directory: {a.out} ({s['seconds']:.0f} s, {len(failed)} failed)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
