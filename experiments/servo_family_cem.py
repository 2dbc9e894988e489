"""Direct search over the servo family beyond theta (issue 35, deliverable 4): the window's
sigma and centre and the feedforward's rate and gain, searched by the cross-entropy method
with theta = 1 on validation episodes, then checked on the held-out validation. An upper
bound for learning these parameters, as docs/results.md's CEM on the weights is for theta.

    .venv/bin/python experiments/servo_family_cem.py RUN_DIR [--iterations 8] [--population 15]
        [--elites 4] [--episodes 30] [--seed 0] [--heldout 100] [--json FILE]
    .venv/bin/python experiments/servo_family_cem.py RUN_DIR --fresh FILE.json [--json OUT]

RUN_DIR gives the model, the features, the task and the starting servo (its servo.json's
served spec). Candidates are scored noise-free on the same `--episodes` validation episodes
(seeds 1,000..; FQI's validation seeds), every candidate of an iteration on the same ones;
the held-out validation (seeds 1,200..1,299, which nothing selects on) flies the start, the
final mean and the best candidate. Searched in these coordinates: log sigma, centre x and y,
log rate, gain (each clipped to the servo's accepted ranges). Prints one line per iteration
and the held-out table; `--json` keeps every candidate with its score.
"""
import argparse
import json
import math
import pathlib
import random
import statistics
import tomllib

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor

NAMES = ["log sigma", "center x", "center y", "log rate", "gain"]
# Lower and upper bounds of each coordinate (the servo's accepted ranges, a little inside).
LO = [math.log(0.01), 0.0, 0.0, math.log(0.001), 0.0]
HI = [math.log(4.0), 1.0, 1.0, math.log(1.0), 4.0]
STD0 = [0.4, 0.08, 0.08, 0.7, 0.4]


def spec_of(p):
    return {"mode": "clip",
            "window": {"sigma": math.exp(p[0]), "center": [p[1], p[2]]},
            "feedforward": {"rate": math.exp(p[3]), "gain": p[4]}}


def params_of(spec):
    w, f = spec["window"], spec["feedforward"]
    w = {"sigma": w, "center": [0.5, 0.5]} if isinstance(w, (int, float)) else w
    f = {"rate": f, "gain": 1.0} if isinstance(f, (int, float)) else f
    if not w["sigma"] or not f["rate"]:
        raise SystemExit("the run's servo needs a window and a feedforward to start from")
    return [math.log(w["sigma"]), w["center"][0], w["center"][1], math.log(f["rate"]), f["gain"]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--population", type=int, default=15)
    ap.add_argument("--elites", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heldout", type=int, default=100)
    ap.add_argument("--json", type=pathlib.Path)
    ap.add_argument("--fresh", type=pathlib.Path,
                    help="fly an earlier search's servos on validation seeds 1,300..1,399")
    args = ap.parse_args()
    bundle = vservo.read_servo_bundle(str(args.run))
    cfg = tomllib.loads((args.run / "config.toml").read_text())
    ex = open_extractor(bundle["features"], backend="onnxruntime")
    model = vservo.BilinearDynamics.load(bundle["model"])
    ones = vservo.Theta.ones(model.n_cl)
    start = params_of(bundle["servo"])
    search = [VALIDATION_BASE + i for i in range(args.episodes)]
    heldout = [VALIDATION_BASE + 200 + i for i in range(args.heldout)]
    if args.fresh:
        earlier = json.loads(args.fresh.read_text())["heldout"]
        fresh = [VALIDATION_BASE + 300 + i for i in range(100)]
        table(model, ones, ex, cfg, fresh, [(k, v["servo"]) for k, v in earlier.items()],
              args.json)
        return

    def cost(p, seeds):
        return vservo.evaluate(model, ones, ex, seeds=seeds, task=cfg["task"], progress=False,
                               servo=spec_of(p))

    rng = random.Random(args.seed)
    mean, std = list(start), list(STD0)
    log = {"start": spec_of(start), "iterations": []}
    best = (cost(start, search).mean, start)
    print(f"start {spec_of(start)}: search cost {best[0]:.3f}", flush=True)
    for it in range(args.iterations):
        cands = [[min(HI[j], max(LO[j], rng.gauss(mean[j], std[j]))) for j in range(5)]
                 for _ in range(args.population)]
        scores = [cost(c, search).mean for c in cands]
        order = sorted(range(len(cands)), key=lambda i: scores[i])
        el = [cands[i] for i in order[:args.elites]]
        mean = [statistics.fmean(c[j] for c in el) for j in range(5)]
        std = [statistics.pstdev([c[j] for c in el]) for j in range(5)]
        if scores[order[0]] < best[0]:
            best = (scores[order[0]], cands[order[0]])
        log["iterations"].append({"candidates": [spec_of(c) for c in cands], "scores": scores,
                                  "mean": spec_of(mean), "std": std})
        print(f"iteration {it}: best {scores[order[0]]:.3f}, elite mean "
              f"{statistics.fmean(scores[i] for i in order[:args.elites]):.3f}, population mean "
              f"{statistics.fmean(scores):.3f}; mean " +
              ", ".join(f"{n} {v:.3f}" for n, v in zip(NAMES, mean)), flush=True)
    log["heldout"] = table(model, ones, ex, cfg, heldout,
                           [("start", spec_of(start)), ("final mean", spec_of(mean)),
                            ("best candidate", spec_of(best[1]))], None)
    if args.json:
        args.json.write_text(json.dumps(log, indent=1))


def table(model, theta, ex, cfg, seeds, servos, out):
    """Fly each (name, spec) of `servos` on `seeds`, print a row each (paired against the
    first), and return (and write to `out`, if given) the costs by name."""
    print("| servo | cost | median | episodes over 3 | first minus this, paired (+: better) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    base, res = None, {}
    for name, spec in servos:
        r = vservo.evaluate(model, theta, ex, seeds=seeds, task=cfg["task"], progress=False,
                            servo=spec)
        if base is None:
            base = r.costs
        d = [a - b for a, b in zip(base, r.costs)]
        se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
        print(f"| {name}: {json.dumps(spec)} | {r.mean:.3f} ± {r.stderr:.3f} | "
              f"{statistics.median(r.costs):.3f} | {sum(c > 3 for c in r.costs)} | "
              f"{statistics.fmean(d):+.3f} ± {se:.3f} |", flush=True)
        res[name] = {"servo": spec, "mean": r.mean, "stderr": r.stderr, "costs": list(r.costs)}
    if out:
        out.write_text(json.dumps({"heldout": res}, indent=1))
    return res


if __name__ == "__main__":
    main()
