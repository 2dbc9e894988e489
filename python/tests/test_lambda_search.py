"""vservo.lambda_search (issue 35): the action weights lambda learned by a coordinate search in
log space, within a trajectory budget that counts every trajectory, and bad inputs that are
exceptions (never a crash)."""

import pytest

import vservo
from conftest import TINY_TASK

QUICK = dict(task=TINY_TASK, parallel=4, progress=False, servo="paper")


def test_lambda_search_counts_its_trajectories_and_keeps_w(tiny_model):
    r = vservo.lambda_search(tiny_model, episodes=2, budget=11, **QUICK)
    # 5 candidates of 2 episodes fit in 11 trajectories, fewer than one sweep needs.
    assert r["trajectories"] == 10 and len(r["steps"]) == 5
    assert [s["trajectories"] for s in r["steps"]] == [2, 4, 6, 8, 10]
    assert r["steps"][0]["lambda"] == [1.0] * 4 and r["steps"][0]["accepted"]
    theta = r["best_theta"]
    assert isinstance(theta, vservo.Theta) and list(theta.w) == [1.0] * tiny_model.n_cl
    kept = [s for s in r["steps"] if s["accepted"]][-1]
    assert list(theta.lambda_) == kept["lambda"] and r["best_score"] == kept["score"]
    # The median of 2 episodes is their mean.
    assert abs(kept["score"] - kept["validation"]["mean"]) < 1e-12
    # The learned servo is what vservo.evaluate flies on the same episodes.
    again = vservo.evaluate(tiny_model, theta, seeds=[1000, 1001], task=TINY_TASK,
                            progress=False, servo="paper")
    assert again.costs == kept["validation"]["costs"]


def test_lambda_search_bad_inputs_are_exceptions(tiny_model):
    for kw, msg in ((dict(episodes=0), "episodes"), (dict(budget=1, episodes=2), "budget"),
                    (dict(factor=1.0), "factor"), (dict(score="best"), "score"),
                    (dict(stepsize=3), "stepsize")):
        with pytest.raises(ValueError, match=msg):
            vservo.lambda_search(tiny_model, **kw, **QUICK)
    with pytest.raises(vservo.InvalidInputError, match="servo spec"):
        vservo.lambda_search(tiny_model, window=0.1, **QUICK)
