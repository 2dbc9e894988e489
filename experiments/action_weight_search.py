"""Learning the servo's action weights lambda in log space (issue 35, docs/results.md "The
drifts, and the action weights that stop them"): a coordinate search with a fixed trajectory
budget, on a few validation episodes, from theta = 1 on a run's servo.

    .venv/bin/python experiments/action_weight_search.py RUN_DIR [--first 0] [--episodes 8]
        [--budget 100] [--factor 10] [--heldout] [--test] [--json FILE]

The search flies every candidate noise-free on the same `--episodes` validation episodes (train
cars, validation seeds 1,000 + first ..), starting from w = 1, lambda = 1. For each action
dimension j in turn it multiplies lambda_j by `--factor` while that lowers the mean cost (and,
when the first step does not, divides by it instead), until the next candidate would pass
`--budget` trajectories (counting the start's). Every trajectory it flies is counted: the
result is a servo learned from at most `--budget` trajectories. w stays 1.

`--heldout` then flies theta = 1 and the learned theta on the held-out validation episodes
(1,200..1,299) and the fresh validation episodes (1,300..1,399), paired; `--test` on the 100
test episodes of both car sets (for a choice already made on validation). RUN_DIR gives the
model, the features, the task and the servo spec (its servo.json and config.toml).
"""
import argparse
import json
import pathlib
import statistics
import tomllib

import numpy as np

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor


def paired(base, costs):
    d = np.asarray(costs) - np.asarray(base)
    se = d.std(ddof=1) / np.sqrt(len(d))
    return {"mean": float(np.mean(costs)), "median": float(np.median(costs)),
            "stderr": float(np.std(costs, ddof=1) / np.sqrt(len(costs))),
            "paired": float(d.mean()), "paired_se": float(se),
            "better": int((d < 0).sum()), "over_3": int(sum(c > 3 for c in costs)),
            "costs": [float(c) for c in costs]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--first", type=int, default=0, help="first validation seed: 1,000 + first")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--factor", type=float, default=10.0)
    ap.add_argument("--heldout", action="store_true")
    ap.add_argument("--test", action="store_true")
    ap.add_argument("--score", choices=("mean", "median"), default="mean",
                    help="what a candidate is scored by on the search episodes")
    ap.add_argument("--baseline", type=pathlib.Path,
                    help="theta = 1's held-out and fresh costs already flown (a JSON of "
                         "fixed_thetas_table.py: its 'theta = 1' entry), instead of flying them")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    if args.factor <= 1 or args.episodes < 1 or args.budget < args.episodes:
        ap.error("--factor must be > 1, --episodes >= 1 and --budget >= --episodes")
    bundle = vservo.read_servo_bundle(str(args.run))
    cfg = tomllib.loads((args.run / "config.toml").read_text())
    ex = (None if bundle["features"] == "pixels"
          else open_extractor(bundle["features"], backend="onnxruntime"))
    model = vservo.BilinearDynamics.load(bundle["model"])
    servo = bundle["servo"]
    w = [1.0] * model.n_cl
    seeds = [VALIDATION_BASE + args.first + i for i in range(args.episodes)]
    used = 0
    trace = []

    def score(lam):
        nonlocal used
        r = vservo.evaluate(model, vservo.Theta(w, lam), ex, seeds=seeds, task=cfg["task"],
                            progress=False, servo=servo)
        used += len(seeds)
        score = r.mean if args.score == "mean" else statistics.median(r.costs)
        trace.append({"lambda": list(lam), "mean": r.mean, "score": score, "trajectories": used})
        print(f"  lambda {[f'{x:g}' for x in lam]}: {score:.4f} ({used} trajectories)", flush=True)
        return score

    lam = [1.0, 1.0, 1.0, 1.0]
    cur = score(lam)
    improved = True
    while improved and used + len(seeds) <= args.budget:
        improved = False
        for j in range(4):
            for f in (args.factor, 1.0 / args.factor):
                moved = False
                while used + len(seeds) <= args.budget:
                    cand = list(lam)
                    cand[j] *= f
                    s = score(cand)
                    if s >= cur:
                        break
                    lam, cur, moved, improved = cand, s, True, True
                if moved:
                    break
    print(f"learned lambda {lam} from {used} trajectories (search episodes {cur:.4f})")
    out = {"command": {k: (str(v) if isinstance(v, pathlib.Path) else v)
                       for k, v in vars(args).items()},
           "servo": servo, "search_seeds": seeds, "trace": trace, "lambda": lam,
           "trajectories": used}
    flights = []
    if args.heldout:
        flights += [("heldout_1200_1299", dict(seeds=[VALIDATION_BASE + 200 + i for i in range(100)])),
                    ("fresh_1300_1399", dict(seeds=[VALIDATION_BASE + 300 + i for i in range(100)]))]
    if args.test:
        flights += [(f"test_{c}", dict(car_set=c, n=100)) for c in ("train", "novel")]
    known = {}
    if args.baseline:
        b = json.loads(args.baseline.read_text())
        known = {"heldout_1200_1299": b["heldout"], "fresh_1300_1399": b["fresh"]}
    for name, kw in flights:
        base = known.get(name) or vservo.evaluate(
            model, vservo.Theta.ones(model.n_cl), ex, task=cfg["task"], progress=False,
            servo=servo, **kw).costs
        mine = vservo.evaluate(model, vservo.Theta(w, lam), ex, task=cfg["task"],
                               progress=False, servo=servo, **kw).costs
        out[name] = {"theta_1": paired(base, base), "learned": paired(base, mine)}
        p = out[name]["learned"]
        print(f"{name}: theta = 1 {statistics.mean(base):.3f} (median {statistics.median(base):.3f}),"
              f" learned {p['mean']:.3f} (median {p['median']:.3f}), paired {p['paired']:+.3f} ± "
              f"{p['paired_se']:.3f}, better in {p['better']} of {len(base)}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
