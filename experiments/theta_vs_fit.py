"""How a learned theta's feature weights relate to the dynamics model's per-term fit (issue 22):
Spearman rank correlations between the weights and each statistic of a run's model-fit.json
(written by an `fqi` run with a model-derived `fqi.init`), per level the weights beside the
statistics.

    .venv/bin/python experiments/theta_vs_fit.py RUN_DIR THETA

THETA: a theta JSON file ({"w": [...], "lambda": [...]}, e.g. RUN_DIR/theta-fqi.json), or
docs/results/trpo-servo/results.json (the last checkpoint's theta of TRPO on the servo's
weights).
"""
import json
import pathlib
import sys

import numpy as np
from scipy.stats import spearmanr

import vservo


def load_theta(path):
    d = json.loads(pathlib.Path(path).read_text())
    if "variants" in d:
        return d["variants"]["servo"]["checkpoints"][-1]["theta"]
    return d


def main():
    run = pathlib.Path(sys.argv[1])
    fit = json.loads((run / "model-fit.json").read_text())
    model = vservo.BilinearDynamics.load(vservo.read_servo_bundle(str(run))["model"])
    theta = load_theta(sys.argv[2])
    w = np.array(theta["w"])
    if len(w) != len(fit):
        sys.exit(f"theta has {len(w)} weights, the fit {len(fit)} terms")
    res = np.array([f["residual"] for f in fit])
    nc = np.array([f["no_change"] for f in fit])
    act = np.array([f["action"] for f in fit])
    za = np.array([f["zero_action"] for f in fit])
    stats = {
        "action |J u|^2": act,
        "1 / action": 1 / act,
        "1 / residual": 1 / res,
        "action / residual": act / res,
        "explained 1 - res / no_change": 1 - res / nc,
        "action reliability (zero_action - residual) / action": (za - res) / act,
    }
    print(f"lambda {np.round(theta['lambda'], 3).tolist()}")
    print("| statistic | Spearman with w |")
    print("| --- | ---: |")
    for name, x in stats.items():
        print(f"| {name} | {spearmanr(w, x).correlation:+.2f} |")
    c = model.channels
    n_levels = len(w) // c
    np.set_printoptions(precision=2, suppress=True, linewidth=160)
    for level in range(n_levels):
        s = slice(level * c, (level + 1) * c)
        print(f"level {level} (terms {s.start}..{s.stop - 1})")
        print("  w          ", w[s])
        print("  action     ", act[s])
        print("  reliability", ((za - res) / act)[s])


if __name__ == "__main__":
    main()
