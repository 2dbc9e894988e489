"""Image strips of held-out validation episodes (issue 22, the servo's spatial window): the goal
image, then frames 25, 50, 75 and 100 of the servo with TRPO-50's theta, one row per episode,
without and with a window (`--window SIGMA`: the servo spec {"window": SIGMA}, the paper's
servo otherwise).

    .venv/bin/python experiments/drift_strip.py RUN_DIR --trpo docs/results/trpo-servo/results.json \
        --episodes 1,16,0 [--window 0.125] --out docs/strips/drift.png

RUN_DIR gives the model, the features and the task; episode k is validation seed 1,200 + k.
"""
import argparse
import json
import pathlib
import tomllib

import numpy as np
from PIL import Image

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--trpo", type=pathlib.Path, required=True)
    ap.add_argument("--episodes", default="1,16,0")
    ap.add_argument("--window", type=float)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args()
    bundle = vservo.read_servo_bundle(str(args.run))  # model file, features, ...
    cfg = tomllib.loads((args.run / "config.toml").read_text())
    ex = open_extractor(bundle["features"], backend="onnxruntime")
    model = vservo.BilinearDynamics.load(bundle["model"])
    t = json.loads(args.trpo.read_text())["variants"]["servo"]["checkpoints"][-1]["theta"]
    theta = vservo.Theta(t["w"], t["lambda"])
    env = vservo.CarFollowEnv(task=cfg["task"])
    rows = []
    for k in [int(e) for e in args.episodes.split(",")]:
        obs, _ = env.reset(options={"episode_seed": VALIDATION_BASE + 200 + k})
        servo = vservo.ServoPolicy(model, theta, obs["goal"], ex,
                                   servo={"window": args.window or 0.0})
        frames, cost = [obs["goal"]], 0.0
        while True:
            obs, r, term, trunc, info = env.step(servo.act_image(obs["image"]))
            cost -= r
            if info["t"] % 25 == 0:
                frames.append(obs["image"])
            if term or trunc:
                break
        frames += [frames[-1]] * (5 - len(frames))
        print(f"episode {k} (seed {VALIDATION_BASE + 200 + k}): cost {cost:.2f}")
        rows.append(np.concatenate(frames, 1))
    img = Image.fromarray(np.concatenate(rows, 0))
    img.resize((img.width * 2, img.height * 2), Image.NEAREST).save(args.out)


if __name__ == "__main__":
    main()
