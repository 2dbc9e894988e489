"""vservo.imitate (issue 35): a ground-truth teacher distilled into theta, DAgger rounds that
count their trajectories, and bad inputs that are exceptions (never a crash)."""

import pytest

import vservo
from conftest import TINY_TASK

QUICK = dict(task=TINY_TASK, parallel=4, progress=False, servo="paper")


def test_imitate_runs_its_rounds_and_counts_their_trajectories(tiny_model):
    r = vservo.imitate(tiny_model, rounds=2, rollouts_per_round=2, validation_episodes=2,
                       residual_episodes=1, **QUICK)
    res = r["result"]
    assert res["training_trajectories"] == 2 * 2
    assert res["selection_trajectories"] == (2 + 1) * 2
    assert [x["actor"] for x in res["rounds"]] == ["teacher", "student"]
    assert isinstance(r["best_theta"], vservo.Theta)
    assert r["teacher"] == "ibvs-bbox" and r["teacher_gain"] == 1.3
    for h in r["held_out"]:
        assert h["car_set"] in ("train", "novel") and h["theta"] >= 0.0


def test_imitate_bad_inputs_are_exceptions(tiny_model):
    with pytest.raises(ValueError, match="rounds"):
        vservo.imitate(tiny_model, rounds=0, **QUICK)
    with pytest.raises(ValueError, match="teacher"):
        vservo.imitate(tiny_model, teacher="zero", **QUICK)
    with pytest.raises(ValueError):
        vservo.imitate(tiny_model, teacher="oracle", **QUICK)
    with pytest.raises(ValueError, match="epochs"):
        vservo.imitate(tiny_model, epochs=3, **QUICK)
    with pytest.raises(vservo.VservoError):
        vservo.imitate(tiny_model, reg=-1.0, **QUICK)
