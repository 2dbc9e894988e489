"""Held-out validation of learned thetas (issue 22): each run's chosen theta flown on validation
episodes no FQI run selects or learns on (train cars; by default seeds 1,200..1,299 of the
validation range: the runs of docs/results.md select and learn on 1,000..1,199 and 1,300.. only,
`fqi.validation_offset` keeping them there), to compare
variants on trajectories that neither their selection nor their learning saw, without
touching the test episodes.

    .venv/bin/python experiments/heldout_validation_column.py RUN_DIR... [--first 200] [--n 100] [--json FILE]
        [--trpo docs/results/trpo-servo/results.json]

(`--trpo`: TRPO-50's last theta on the servo's weights too, flown with the first run's model,
features and servo: the yardstick on the same episodes. Each run's theta flies under the
servo spec its run learned with, `servo.json`'s (box mode, spatial window, feedforward);
`--window S` flies every theta under a window of std S instead, `--window 0` under none;
likewise the servo's feedforward, `--feedforward R`.)

Prints one row per run and one per variant (the runs' names without `-seedK`, `+stK`, `+voK`:
their replicates), mean +- standard error over episodes.
"""
import argparse
import json
import pathlib
import re
import statistics
import tomllib

import vservo
from vservo.features import open_extractor

from vservo.baselines.episodes import VALIDATION_BASE


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=pathlib.Path, nargs="+")
    ap.add_argument("--first", type=int, default=200, help="first held-out validation seed offset")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--json", type=pathlib.Path)
    ap.add_argument("--trpo", type=pathlib.Path, help="TRPO on the servo's weights: results.json")
    ap.add_argument("--window", type=float, help="fly every theta under this servo window (0: none)")
    ap.add_argument("--feedforward", type=float,
                    help="fly every theta under this servo feedforward rate (0: none)")
    args = ap.parse_args()
    seeds = [VALIDATION_BASE + args.first + i for i in range(args.n)]
    extractors, models, out = {}, {}, {}
    for run in args.runs:
        # The FQI servo as the run recorded it: model file, features, servo spec.
        bundle = vservo.read_servo_bundle(str(run), "fqi")
        cfg = tomllib.loads((run / "config.toml").read_text())
        spec = bundle["features"]
        if spec not in extractors:  # pixel models take none (evaluate computes the pixels)
            extractors[spec] = (None if spec == "pixels"
                                else open_extractor(spec, backend="onnxruntime"))
        if bundle["model"] not in models:
            models[bundle["model"]] = vservo.BilinearDynamics.load(bundle["model"])
        thetas = [(run.name, json.loads((run / "theta-fqi.json").read_text()))]
        if args.trpo and run == args.runs[0]:
            trpo = json.loads(args.trpo.read_text())["variants"]["servo"]["checkpoints"][-1]
            thetas.append(("TRPO-50 on the servo's weights", trpo["theta"]))
        servo = dict(bundle["servo"])  # the spec's dict form: mode, window, feedforward
        if args.window is not None:
            servo["window"] = args.window
        if args.feedforward is not None:
            servo["feedforward"] = args.feedforward
        for name, t in thetas:
            theta = vservo.Theta(t["w"], t["lambda"])
            r = vservo.evaluate(models[bundle["model"]], theta, extractors[spec], seeds=seeds,
                                task=cfg["task"], progress=False, servo=servo)
            out[name] = {"mean": r.mean, "stderr": r.stderr, "costs": list(r.costs)}
            print(f"| {name} | {r.mean:.2f} ± {r.stderr:.2f} |", flush=True)
    groups = {}
    for name, r in out.items():
        g = re.sub(r"(\+st\d+|\+vo\d+)", "", re.sub(r"-seed\d+$", "", name))
        groups.setdefault(g, []).append(r["mean"])
    print()
    print("| variant | runs | held-out validation, mean over runs |")
    print("| --- | ---: | ---: |")
    for g, v in sorted(groups.items(), key=lambda kv: statistics.mean(kv[1])):
        print(f"| {g} | {len(v)} | {statistics.mean(v):.2f} |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
