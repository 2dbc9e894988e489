"""The stress suite from Python (issue 36): ``vservo.stress`` (the Rust suite, conversion only)
and its resume, the conditions defined once in Rust, and IBVS on OpenCV trackers merged into
the same stress.json / stress.md (``python -m vservo.baselines stress``), on the Rust cells'
episodes, resumed per cell. A tiny pixel run (horizon 8) keeps it quick."""

import json
import os

import pytest
from conftest import require

import vservo
from vservo import _core
from vservo.baselines import episodes as ep

TINY_RUN = {
    "features": "pixels",
    "servo": {"mode": "clip", "window": 0.0, "feedforward": 0.0},
    "methods": ["zero", "unweighted"],
    "n_test": 2,
    "parallel": 4,
    "strips": 0,
    "task": {"horizon": 8},
    "data": {"trajectories": 3, "steps": 8, "seed": 0, "parallel": 4},
    "train": {"iterations": 150, "seed": 0},
}
RUST_METHODS = ["served", "paper", "zero", "ibvs-gt-box"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress")
    vservo.run_pipeline(TINY_RUN, out=str(out / "run"), cache=str(out / "cache"), progress=False)
    return str(out / "run")


def _cells(report, condition=None, method=None):
    return [c for c in report["cells"]
            if (condition is None or c["condition"] == condition)
            and (method is None or c["method"] == method)]


def test_the_conditions_come_from_rust_as_task_dicts(run_dir):
    conds = vservo.stress_conditions()
    names = [n for n, _, _ in conds]
    assert names[0] == "default" and len(set(names)) == len(names) >= 10
    tasks = {n: t for n, _, t in conds}
    assert tasks["speed-2.5"]["car_speed"] == 2.5
    assert tasks["delay-1"]["stress"]["action_delay"] == 1
    assert tasks["default"] == vservo.VecTask(1).params
    # On a run: its task (horizon 8) under each condition; a VecTask takes the dict as is.
    on_run = {n: t for n, _, t in vservo.stress_conditions(run_dir)}
    assert all(t["horizon"] == 8 for t in on_run.values())
    assert vservo.VecTask(1, on_run["noise"]).params == on_run["noise"]


def test_stress_flies_the_rust_methods_and_resumes(run_dir):
    r = vservo.stress(run_dir, n_test=2, conditions=["speed-0"], progress=False)
    assert r["methods"] == RUST_METHODS
    assert [c["name"] for c in r["conditions"]] == ["speed-0"]
    assert len(r["cells"]) == 2 * len(RUST_METHODS)
    for c in r["cells"]:
        assert len(c["cost"]["costs"]) == 2 and 0 <= c["kept"] <= 1
        assert 0 < c["steps_to_loss"] <= 8
    assert _cells(r, method="ibvs-gt-box")[0]["gain"] == pytest.approx(1.30)
    first = _cells(r, "speed-0")
    # A later call adds a row (in the fixed order) and keeps the cells it has.
    r2 = vservo.stress(run_dir, n_test=2, conditions=["default"], progress=False)
    assert [c["name"] for c in r2["conditions"]] == ["default", "speed-0"]
    assert _cells(r2, "speed-0") == first
    with open(os.path.join(run_dir, "stress.json")) as f:
        assert json.load(f) == r2
    md = open(os.path.join(run_dir, "stress.md")).read()
    assert "| default |" in md and "| speed-0 |" in md


def test_bad_arguments_are_clear_errors(run_dir, tmp_path):
    with pytest.raises(vservo.InvalidInputError,
                       match=r'unknown stress condition "fog".*speed-2\.5'):
        vservo.stress(run_dir, n_test=1, conditions=["fog"], progress=False)
    with pytest.raises(ValueError, match="n_test"):
        vservo.stress(run_dir, n_test=0, progress=False)
    with pytest.raises(vservo.VservoFileNotFoundError, match="config.toml"):
        vservo.stress(str(tmp_path / "nothing"), progress=False)
    with pytest.raises(vservo.InvalidInputError, match="unknown stress condition"):
        _core.stress_plan(run_dir, "ibvs-kcf", 2, 1.5, ["fog"])
    with pytest.raises(vservo.InvalidInputError, match="served"):
        _core.stress_add_cells(run_dir, [{"condition": "default", "cars": "train",
                                          "method": "served", "outcomes": [
                                              {"cost": 1.0, "steps": 8, "kept": True}]}])


def test_tracker_stress_merges_its_columns_into_the_one_report(run_dir):
    require("cv2")
    from vservo.baselines.opencv import tracker_policy
    from vservo.baselines.stress import run_tracker_stress

    before = vservo.stress(run_dir, n_test=2, conditions=["speed-0"], progress=False)
    plan = _core.stress_plan(run_dir, "ibvs-kcf", 2, 1.5, ["speed-0"])
    # The Rust cells' episodes: the first n test episodes of each car set.
    assert [(e["car_set"], e["seed"]) for e in plan["episodes"]] == [
        (e.car_set, e.seed) for cs in ep.CAR_SETS for e in ep.test_episodes(cs, 2)]
    out = run_tracker_stress(run_dir, ["kcf", "csrt"], n_test=2, n_tests={"csrt": 1},
                             conditions=["speed-0"], progress=False)
    r = out["report"]
    assert r["methods"] == RUST_METHODS + ["ibvs-kcf", "ibvs-csrt"]
    assert [(t["method"], t["n"]) for t in out["timing"]] == [
        ("ibvs-kcf", 2), ("ibvs-kcf", 2), ("ibvs-csrt", 1), ("ibvs-csrt", 1)]
    for c in _cells(before):  # the Rust cells are kept as they were
        assert c in r["cells"]
    kcf = _cells(r, "speed-0", "ibvs-kcf")
    assert [c["cars"] for c in kcf] == list(ep.CAR_SETS)
    assert all(c["gain"] == 1.5 and len(c["cost"]["costs"]) == 2 for c in kcf)
    assert all(len(c["cost"]["costs"]) == 1 for c in _cells(r, "speed-0", "ibvs-csrt"))
    # The cell's statistics are those of the same episodes flown directly.
    task = {n: t for n, _, t in vservo.stress_conditions(run_dir)}["speed-0"]
    direct = ep.run_episodes(tracker_policy("kcf", 1.5, task=task),
                             ep.test_episodes(ep.TRAIN_CARS, 2), n_envs=2, task=task)
    train = kcf[0]
    assert train["cost"]["costs"] == pytest.approx(direct.costs)
    m, s = ep.mean_stderr(direct.costs)
    assert (train["cost"]["mean"], train["cost"]["stderr"]) == pytest.approx((m, s))
    kept = [x.termination == "horizon" for x in direct.results]
    assert train["kept"] == pytest.approx(sum(kept) / 2)
    assert train["steps_to_loss"] == pytest.approx(sum(x.steps for x in direct.results) / 2)
    md = open(os.path.join(run_dir, "stress.md")).read()
    assert "ibvs-csrt" in md and "(n = 1)" in md and "ibvs-kcf at gain 1.50" in md
    # Resume: nothing left to fly; another n flies again.
    again = run_tracker_stress(run_dir, ["kcf"], n_test=2, conditions=["speed-0"],
                               progress=False)
    assert again["timing"] == [] and again["report"] == r
    with pytest.raises(vservo.InvalidInputError, match="unknown trackers"):
        run_tracker_stress(run_dir, ["c-cot"], n_test=1, progress=False)
    with pytest.raises(vservo.InvalidInputError, match=r'unknown stress condition "fog"'):
        run_tracker_stress(run_dir, ["kcf"], n_test=1, conditions=["fog"], progress=False)
