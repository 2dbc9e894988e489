"""Sweeps on Ray (the `ray` extra): same results as sequential runs, shared artifacts built
once, failing cells reported while the rest go on, interrupted sweeps resume."""

import json
import os

from vservo import run_pipeline
from vservo.sweep import load_grid, run_sweep

GRID = """
[sweep]
name = "test"
cpus_per_cell = 1
memory_gb = 1

[base]
parallel = 4
strips = 0
task = { horizon = 20 }
data = { trajectories = 6, steps = 10, parallel = 4 }
train = { iterations = 150 }
fqi = { sampling_iters = 1, rollouts_per_iter = 2, fqi_iters = 2 }

[grid]
methods = [["zero", "unweighted"], ["fqi"]]
n_test = [2, 0]
"""


def _strip(res):
    """Results without wall-clock fields."""
    return [(m["method"], m["theta"], m["train_cars"], m["novel_cars"], m["curve"])
            for m in res["results"]]


def test_sweep_on_ray(tmp_path):
    grid_file = tmp_path / "grid.toml"
    grid_file.write_text(GRID)
    grid = load_grid(str(grid_file))
    assert len(grid.cells) == 4
    out = tmp_path / "sweep"
    logs = []
    s = run_sweep(grid, str(out), local_cpus=2, log=logs.append)
    status = {c["name"]: c for c in s["cells"]}
    good = [c for c in s["cells"] if c["config"]["n_test"] == 2]
    bad = [c for c in s["cells"] if c["config"]["n_test"] == 0]
    assert all(c["status"] == "done" for c in good), status
    # A bad config value fails its cell (reported with its error, retried once) only.
    assert all(c["status"] == "failed" and ("n_test" in c["error"] or "no episodes" in c["error"])
               for c in bad), status
    assert all(c["attempts"] == 2 for c in bad)
    # The shared data set, features and model were each built once for four cells.
    assert {k: len(v) for k, v in s["builds"].items()} == {"data": 1, "features": 1, "model": 1}
    assert any("done" in line and "failed" in line for line in logs)
    md = (out / "results.md").read_text()
    assert "FQI (ours)" in md and "unweighted servo" in md
    assert (out / "results.csv").read_text().count("\n") == 1 + 3  # zero, unweighted, fqi

    # The same cells sequentially, in this process, without Ray: identical results.
    for c in good:
        res_ray = json.loads((out / "cells" / c["name"] / "results.json").read_text())
        res_seq = run_pipeline(c["config"], out=str(tmp_path / "seq" / c["name"]),
                               cache=str(tmp_path / "seq-cache"), progress=False)
        assert _strip(res_ray) == _strip(res_seq)

    # Interrupted sweep: one finished cell lost its results; rerunning redoes only that one.
    keep, lose = good
    keep_file = out / "cells" / keep["name"] / "results.json"
    stamp = os.stat(keep_file).st_mtime_ns
    os.remove(out / "cells" / lose["name"] / "results.json")
    s2 = run_sweep(load_grid(str(grid_file)), str(out), local_cpus=2, log=lambda *_: None)
    st2 = {c["name"]: c["status"] for c in s2["cells"]}
    assert st2[keep["name"]] == "done (resumed)" and st2[lose["name"]] == "done"
    assert os.stat(keep_file).st_mtime_ns == stamp
    assert s2["builds"] == {}, "artifacts come from the cache the first sweep filled"
