"""The servo's spatial window (issue 22): fixed thetas flown under windows of several widths on
the held-out validation episodes (train cars, validation seeds 1,200..1,299, which no FQI run
selects or learns on; see experiments/heldout_validation_column.py), to choose a window on
validation alone.

    .venv/bin/python experiments/fixed_thetas_table.py RUN_DIR --windows 0,0.0625,0.125,0.1875,0.25
        [--trpo docs/results/trpo-servo/results.json] [--runs RUN_DIR...] [--lambdas 0.3,3]
        [--feedforwards 0,0.1] [--growths 1,2] [--theta-files THETA.json...] [--test] [--json FILE]

RUN_DIR gives the model, the features and the task (its servo.json and config.toml). Thetas:
theta = 1 (the unweighted servo), TRPO-50's last theta on the servo's weights with --trpo, and
the FQI theta of each --runs directory, each --theta-files file; `--lambdas` adds theta = 1 with every lambda_j set to
each value; `--feedforwards` flies each under the servo's feedforward of its prediction
residual at each rate (0: none); `--growths` flies each window with each growth (level l's std
is sigma x growth^l, level 0 the finest; 1: one sigma on every level). Window 0 is none (the paper's servo); the others are
the window's std in fractions of the image width (0.125: 16 px of 128). Each is the servo
spec {"mode": "clip", "window": W, "feedforward": F} (the run's own spec is not used). `--test` flies the n
test episodes of both car sets instead (for the row of a choice already made). Prints mean +-
standard error over the episodes, the median and how many cost over 3 (the drifts).
"""
import argparse
import json
import pathlib
import statistics
import tomllib

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--windows", default="0,0.0625,0.125,0.1875,0.25")
    ap.add_argument("--trpo", type=pathlib.Path)
    ap.add_argument("--runs", type=pathlib.Path, nargs="*", default=[])
    ap.add_argument("--theta-files", type=pathlib.Path, nargs="*", default=[],
                    help='theta JSON files ({"w": [...], "lambda": [...]}), each named by its stem')
    ap.add_argument("--first", type=int, default=200)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--feedforwards", default="0",
                    help="feedforward rates of the servo's residual mean (0: none)")
    ap.add_argument("--growths", default="1",
                    help="window growths: level l's std is sigma x growth^l (1: one sigma)")
    ap.add_argument("--lambdas", default="", help="theta = 1 with lambda = each of these too")
    ap.add_argument("--test", action="store_true",
                    help="fly the n test episodes of each car set instead (after a choice)")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    bundle = vservo.read_servo_bundle(str(args.run))  # model file, features, ...
    cfg = tomllib.loads((args.run / "config.toml").read_text())
    # Pixel models take no extractor (vservo.evaluate computes the pixel features itself).
    ex = (None if bundle["features"] == "pixels"
          else open_extractor(bundle["features"], backend="onnxruntime"))
    model = vservo.BilinearDynamics.load(bundle["model"])
    seeds = [VALIDATION_BASE + args.first + i for i in range(args.n)]
    thetas = [("theta = 1", vservo.Theta.ones(model.n_cl))]
    for lam in [float(x) for x in args.lambdas.split(",") if x]:
        thetas.append((f"w = 1, lambda = {lam:g}", vservo.Theta([1.0] * model.n_cl, [lam] * 4)))
    if args.trpo:
        t = json.loads(args.trpo.read_text())["variants"]["servo"]["checkpoints"][-1]["theta"]
        thetas.append(("TRPO-50 on the servo's weights", vservo.Theta(t["w"], t["lambda"])))
    for r in args.runs:
        t = json.loads((r / "theta-fqi.json").read_text())
        thetas.append((r.name, vservo.Theta(t["w"], t["lambda"])))
    for f in args.theta_files:
        t = json.loads(f.read_text())
        thetas.append((f.stem, vservo.Theta(t["w"], t["lambda"])))
    out = {}
    print("| theta | window | feedforward | held-out validation | median | episodes over 3 |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, theta in thetas:
        grid = [(w, g, ff) for w in [float(x) for x in args.windows.split(",")]
                for g in [float(x) for x in args.growths.split(",")] if w or g == 1
                for ff in [float(x) for x in args.feedforwards.split(",")]]
        for w, g, ff in grid:
            window = w if g == 1 else {"sigma": w, "center": [0.5, 0.5], "growth": g}
            servo = {"mode": "clip", "window": window, "feedforward": ff}  # 0: none
            key = (f"{name} @ {w:g}" + (f" growth {g:g}" if g != 1 else "")
                   + (f" ff {ff:g}" if ff else ""))
            wname = f"{w:g}" + (f" growth {g:g}" if g != 1 else "")
            if args.test:
                for cars in ("train", "novel"):
                    r = vservo.evaluate(model, theta, ex, car_set=cars, n=args.n,
                                        task=cfg["task"], progress=False, servo=servo)
                    print(f"| {name} | {wname} | {ff:g} | test, {cars} cars: {r.mean:.2f} ± "
                          f"{r.stderr:.2f} | {statistics.median(r.costs):.2f} "
                          f"| {sum(c > 3 for c in r.costs)} |", flush=True)
                    out[f"{key} test {cars}"] = {"mean": r.mean, "stderr": r.stderr,
                                                 "costs": list(r.costs)}
                continue
            r = vservo.evaluate(model, theta, ex, seeds=seeds, task=cfg["task"],
                                progress=False, servo=servo)
            over = sum(c > 3 for c in r.costs)
            med = statistics.median(r.costs)
            print(f"| {name} | {wname} | {ff:g} | {r.mean:.2f} ± {r.stderr:.2f} | {med:.2f} "
                  f"| {over} |", flush=True)
            out[key] = {"mean": r.mean, "stderr": r.stderr, "costs": list(r.costs)}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
