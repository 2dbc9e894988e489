"""What the drifts are (issue 35, docs/results.md "The drifts, and the action weights that stop
them"): a run's servo flown through its Python twin (`vservo.ServoPolicy` in a
`vservo.env.CarFollowEnv` loop) on validation episodes, with the car's ground-truth position in
the camera frame recorded at every step. Prints, for every episode that costs over
`--over`, its cost, how it ended, and every 6th step's car offset from its goal position in
the image (x, y), depth Z and action; then the depth at the end of the others.

    .venv/bin/python experiments/drift_anatomy.py RUN_DIR [--first 300] [--n 100] [--over 1]
        [--theta THETA.json] [--json FILE]

RUN_DIR gives the model, the features, the task and the servo spec (its servo.json and
config.toml); episode k is validation seed 1,000 + first + k (train cars). theta = 1 unless
--theta. Its costs are bitwise `vservo.evaluate`'s on the same seeds.
"""
import argparse
import json
import pathlib
import statistics
import tomllib

import numpy as np

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.env import CarFollowEnv
from vservo.features import open_extractor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--first", type=int, default=300)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--over", type=float, default=1.0)
    ap.add_argument("--theta", type=pathlib.Path)
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    bundle = vservo.read_servo_bundle(str(args.run))
    cfg = tomllib.loads((args.run / "config.toml").read_text())
    ex = open_extractor(bundle["features"], backend="onnxruntime")
    model = vservo.BilinearDynamics.load(bundle["model"])
    if args.theta:
        t = json.loads(args.theta.read_text())
        theta = vservo.Theta(t["w"], t["lambda"])
    else:
        theta = vservo.Theta.ones(model.n_cl)
    env = CarFollowEnv("train", task=cfg["task"])
    eps = []
    for i in range(args.n):
        seed = VALIDATION_BASE + args.first + i
        obs, info = env.reset(options={"episode_seed": seed, "car_set": "train"})
        pol = vservo.ServoPolicy(model, theta, obs["goal"], features=ex, servo=bundle["servo"])
        rec = {"seed": seed, "goal": [float(x) for x in info["goal_in_camera"]], "steps": []}
        while True:
            u = pol.act_image(obs["image"])
            obs, _, term, trunc, info = env.step(u)
            rec["steps"].append({"u": [float(x) for x in u], "c": info["cost"],
                                 "cam": [float(x) for x in info["car_in_camera"]]})
            if term or trunc:
                rec["termination"] = info["termination"]
                break
        rec["cost"] = sum(s["c"] for s in rec["steps"])
        eps.append(rec)
    costs = [e["cost"] for e in eps]
    print(f"mean {statistics.mean(costs):.3f}, median {statistics.median(costs):.3f}")
    bad = [e for e in eps if e["cost"] > args.over]
    for e in bad:
        gx, gy = e["goal"][0] / e["goal"][2], e["goal"][1] / e["goal"][2]
        print(f"seed {e['seed']}: cost {e['cost']:.2f}, {e['termination']} after "
              f"{len(e['steps'])} steps")
        for k in [*range(0, len(e["steps"]), 6), len(e["steps"]) - 1]:
            s = e["steps"][k]
            x, y, z = s["cam"]
            print(f"  t {k + 1:3d}: x {x / z - gx:+.3f}, y {y / z - gy:+.3f}, Z {z:5.1f} m, "
                  f"u {[round(v, 2) for v in s['u']]}")
    rest = [e["steps"][-1]["cam"][2] for e in eps if e["cost"] <= args.over]
    print(f"{len(bad)} of {len(eps)} cost over {args.over:g} ({sum(e['cost'] for e in bad):.1f} "
          f"of {sum(costs):.1f}); their depth at the end: "
          f"{[round(e['steps'][-1]['cam'][2], 1) for e in bad]} m; the others': median "
          f"{np.median(rest):.1f} m, 5th percentile {np.percentile(rest, 5):.1f} m")
    if args.json:
        args.json.write_text(json.dumps(eps))


if __name__ == "__main__":
    main()
