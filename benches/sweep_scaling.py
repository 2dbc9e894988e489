"""Scaling of `vservo.sweep` (issue 12): the wall time of one fixed small grid run

* sequentially in this process, without Ray (the baseline: `vservo.run_pipeline` per cell),
* on a local Ray with 1 and with 2 workers (CPUs),
* on a two-"node" Ray cluster on this machine (`ray start --head` with 1 CPU plus a second
  raylet with 1 CPU on other ports), driven through `--address`,

all in one run, against one warm artifact cache (the shared data set and models are built
before the timings, so every mode times the same cell work). Prints a markdown table with
each mode's fixed cost (the same sweep rerun once every cell is done: Ray's start and stop),
the cells' time (the rest), the speed-up of the cells against 1 worker, and the overhead per
cell (worker-seconds beyond the sequential run's).

Run: .venv/bin/python benches/sweep_scaling.py [--out DIR] [--seeds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Tuple

from vservo import run_pipeline
from vservo.sweep import load_grid, run_sweep

GRID = """
[sweep]
name = "scaling"
cpus_per_cell = 1
memory_gb = 1

[base]
n_test = 16
parallel = 8
strips = 0
task = {{ horizon = 60 }}
data = {{ trajectories = 8, steps = 20, parallel = 4 }}
train = {{ iterations = 300 }}
fqi = {{ sampling_iters = 2, rollouts_per_iter = 5, fqi_iters = 2 }}

[grid]
methods = [["zero", "unweighted"], ["fqi"]]
seed = {seeds}
"""


def ray_cli() -> str:
    return os.path.join(os.path.dirname(sys.executable), "ray")


def timed_sweep(grid_file: str, out: str, cache: str, **kw) -> Tuple[float, float]:
    """Wall time of the sweep, and of the same sweep again once every cell is done (Ray's
    start and stop, the resume check: the fixed cost of a sweep)."""
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    s = run_sweep(load_grid(grid_file), out, cache=cache, log=lambda *_: None, **kw)
    dt = time.perf_counter() - t
    bad = [c["name"] for c in s["cells"] if c["status"] != "done"]
    if bad:
        raise SystemExit(f"cells failed: {bad}")
    t = time.perf_counter()
    run_sweep(load_grid(grid_file), out, cache=cache, log=lambda *_: None, **kw)
    return dt, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="scratch directory (default: a temporary one)")
    ap.add_argument("--seeds", type=int, default=2,
                    help="data seeds (each one data set and model; 2 cells per seed)")
    a = ap.parse_args()
    root = a.out or tempfile.mkdtemp(prefix="vservo-scaling-")
    os.makedirs(root, exist_ok=True)
    grid_file = os.path.join(root, "grid.toml")
    with open(grid_file, "w") as f:
        f.write(GRID.format(seeds=list(range(a.seeds))))
    cache = os.path.join(root, "cache")
    grid = load_grid(grid_file)
    n = len(grid.cells)

    # Warm the cache (data sets, features, models) so every mode times the same cell work.
    for c in grid.cells:
        run_pipeline(c.config, out=os.path.join(root, "warm", c.name), cache=cache,
                     progress=False, threads=1)

    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    for c in grid.cells:
        run_pipeline(c.config, out=os.path.join(root, "seq", c.name), cache=cache,
                     progress=False, threads=1)
    t_seq = time.perf_counter() - t

    t1 = timed_sweep(grid_file, os.path.join(root, "ray1"), cache, local_cpus=1)
    t2 = timed_sweep(grid_file, os.path.join(root, "ray2"), cache, local_cpus=2)

    # Two "nodes" on this machine: a head and a second raylet, 1 CPU each.
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="1")
    port = 6391
    common = ["--num-cpus", "1", "--disable-usage-stats"]
    subprocess.run([ray_cli(), "stop", "--force"], env=env, capture_output=True)
    try:
        subprocess.run([ray_cli(), "start", "--head", "--port", str(port),
                        "--include-dashboard=false", "--node-manager-port", "6392",
                        "--object-manager-port", "6393", *common],
                       env=env, check=True, capture_output=True)
        subprocess.run([ray_cli(), "start", "--address", f"127.0.0.1:{port}",
                        "--node-manager-port", "6394", "--object-manager-port", "6395",
                        *common], env=env, check=True, capture_output=True)
        import ray

        ray.init(address=f"127.0.0.1:{port}", log_to_driver=False)
        n_nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        ray.shutdown()
        t_nodes = timed_sweep(grid_file, os.path.join(root, "nodes"), cache,
                              address=f"127.0.0.1:{port}")
    finally:
        subprocess.run([ray_cli(), "stop", "--force"], env=env, capture_output=True)

    rows = [
        ("sequential, one process, no Ray", (t_seq, 0.0), 1),
        ("local Ray, 1 worker", t1, 1),
        ("local Ray, 2 workers", t2, 2),
        (f"Ray cluster, {n_nodes} nodes x 1 CPU (head + second raylet)", t_nodes, 2),
    ]
    print(f"grid: {n} cells ({a.seeds} data sets/models, shared); cache warm; "
          f"load average before: {load0:.1f}, after: {os.getloadavg()[0]:.1f}")
    print()
    print("| mode | wall time (s) | of it fixed (Ray start/stop, s) | cells (s) "
          "| speed-up vs 1 worker, cells | overhead per cell vs sequential (s) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    base = t1[0] - t1[1]
    for name, (tt, fixed), workers in rows:
        cells = tt - fixed
        over = (cells * workers - t_seq) / n
        print(f"| {name} | {tt:.1f} | {fixed:.1f} | {cells:.1f} | {base / cells:.2f}x "
              f"| {over:+.2f} |")
    with open(os.path.join(root, "scaling.json"), "w") as f:
        json.dump({"cells": n, "seconds": {r[0]: r[1] for r in rows}}, f, indent=2)


if __name__ == "__main__":
    main()
