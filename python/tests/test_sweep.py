"""Sweeps on Ray (the `ray` extra): same results as sequential runs, shared artifacts built
once, failing cells reported while the rest go on, interrupted sweeps resume."""

import json
import os

import pytest
from conftest import require

require("ray")

from vservo import run_pipeline  # noqa: E402
from vservo.sweep import load_grid, run_sweep  # noqa: E402

pytestmark = pytest.mark.ray

GRID = """
[sweep]
name = "test"
cpus_per_cell = 1
memory_gb = 1

[base]
# Pixels and the paper's servo (the base config is the main job's: deep features, a window
# and a feedforward, 1,000 trajectories; the data set's size is stated below).
features = "pixels"
servo = { mode = "clip", window = 0.0, feedforward = 0.0 }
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


@pytest.mark.slow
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


CLASSICAL_GRID = """
[sweep]
name = "classical-test"
kind = "classical"
cpus_per_cell = 1
memory_gb = 1

[base]
gains = [0.5, 1.0]
n_test = 2
parallel = 4
task = { horizon = 20 }

[grid]
variant = ["zero", "pbvs-next-pose", "no-such-variant"]
"""


def _classical_strip(res):
    """Classical results without wall-clock fields and timings."""
    return [(r["variant"], r["gain"], r["search"], r["train_cars"], r["novel_cars"],
             r["train_summary"], r["novel_summary"]) for r in res["rows"]]


@pytest.mark.slow
def test_classical_sweep_on_ray(tmp_path):
    from vservo import run_classical

    grid_file = tmp_path / "grid.toml"
    grid_file.write_text(CLASSICAL_GRID)
    grid = load_grid(str(grid_file))
    assert grid.kind == "classical" and len(grid.cells) == 3
    assert [c.config["variants"] for c in grid.cells] == [["zero"], ["pbvs-next-pose"],
                                                          ["no-such-variant"]]
    assert all("torch_threads" not in c.config for c in grid.cells)
    out = tmp_path / "sweep"
    logs = []
    s = run_sweep(grid, str(out), local_cpus=2, log=logs.append)
    by_variant = {c["config"]["variants"][0]: c for c in s["cells"]}
    good = [by_variant["zero"], by_variant["pbvs-next-pose"]]
    bad = by_variant["no-such-variant"]
    assert all(c["status"] == "done" for c in good), s["cells"]
    # The unknown variant fails its cell alone, retried once and reported with its error.
    assert bad["status"] == "failed" and "no-such-variant" in bad["error"], bad
    assert bad["attempts"] == 2
    assert any(bad["name"] in line and "failed" in line for line in logs)
    assert s["builds"] == {}, "classical cells share no artifacts"
    md = (out / "results.md").read_text()
    assert "zero action" in md and "PBVS: next frame's car pose, use rotation" in md
    assert "(0.50)" in md or "(1.00)" in md
    assert (out / "results.csv").read_text().count("\n") == 1 + 2

    # The same configs sequentially, in this process, without Ray: identical costs and gains.
    for c in good:
        res_ray = json.loads((out / "cells" / c["name"] / "results.json").read_text())
        res_seq = run_classical(c["config"], out=str(tmp_path / "seq" / c["name"]),
                                progress=False)
        assert _classical_strip(res_ray) == _classical_strip(res_seq)
        assert (tmp_path / "seq" / c["name"] / "results.md").exists()
    pbvs = json.loads((out / "cells" / good[1]["name"] / "results.json").read_text())["rows"][0]
    assert pbvs["gain"] in (0.5, 1.0) and len(pbvs["search"]["points"]) == 2

    # Resume: the finished cells are skipped, the failed one is tried again.
    s2 = run_sweep(load_grid(str(grid_file)), str(out), local_cpus=2, log=lambda *_: None)
    st2 = {c["name"]: c["status"] for c in s2["cells"]}
    assert [st2[c["name"]] for c in good] == ["done (resumed)"] * 2
    assert st2[bad["name"]] == "failed"


def test_classical_sweep_grid_file_and_bad_config(tmp_path):
    from vservo import InvalidInputError, run_classical

    repo = os.path.join(os.path.dirname(__file__), "..", "..")
    full = load_grid(os.path.join(repo, "sweeps", "ibvs.toml"))
    small = load_grid(os.path.join(repo, "sweeps", "ibvs.toml"), "small")
    assert [c.config["variants"][0] for c in full.cells] == [
        "zero", "ibvs-bbox", "ibvs-next-bbox", "pbvs-pose", "pbvs-pose-no-rotation",
        "pbvs-next-pose", "pbvs-next-pose-no-rotation"]
    assert full.cells[0].config["n_test"] == 100 and small.cells[0].config["n_test"] == 20
    assert small.cells[0].config["gains"] == "0.1:2.0:0.1"
    # Bad values are refused before any work, and before `out` is created.
    for bad in ({"n_test": 0}, {"variants": ["nope"]}, {"gainz": [1.0]}, {"gains": "1:0:0.1"},
                {"gains": [-1.0]}, {"task": {"horizon": 0}}):
        with pytest.raises(InvalidInputError):
            run_classical(bad, out=str(tmp_path / "never"), progress=False)
    assert not (tmp_path / "never").exists()
