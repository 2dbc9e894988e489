"""Two servo variants tried before the spatial window (issue 22, docs/results.md "The servo's
spatial window"), on the held-out validation episodes (validation seeds 1,200..1,299):

* `prior`: a prior toward the previous action, u = argmin |z - J u|^2_D + sum lambda_j u_j^2 +
  mu s |u - u_prev|^2 (s = trace(J^T D J) / 4 at that step), through a numpy copy of the
  servo (it reproduces `ServoPolicy`'s actions to 1e-7, but the closed loop is sensitive to
  the last digits: a drifting episode may go either way, so its mu = 0 row, 2.48 for TRPO's
  theta against the Rust servo's 2.39, is the baseline to compare with; another summation
  order gives other per-episode costs);
* `levels`: the pyramid's levels reweighted (theta's w of level l times a factor), through
  `vservo.evaluate`.

    .venv/bin/python experiments/servo_prior_levels.py RUN_DIR --trpo docs/results/trpo-servo/results.json \
        {prior --mus 0,0.3,1,3,10 | levels}

Thetas: TRPO-50's last theta on the servo's weights and RUN_DIR's FQI theta.
"""
import argparse
import json
import pathlib
import tomllib

import numpy as np

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor

LEVEL_SCALES = [(1, 1, 1), (1, 2, 4), (1, 4, 16), (0.25, 1, 4), (1, 1, 0), (1, 0, 0)]


def weighted_terms(model, w, goal, feat):
    """H = sum_cl w_cl J^T J / |y| and g = sum_cl w_cl J^T z / |y| via predict() (w indexed
    l * C + c, as theta's)."""
    f0 = model.predict(feat, [0, 0, 0, 0])
    js = [[a - b for a, b in zip(model.predict(feat, list(e)), f0)] for e in np.eye(4)]
    H, g = np.zeros((4, 4)), np.zeros(4)
    for l in range(len(f0)):
        c_n, n = f0[l].shape[0], f0[l].shape[1] * f0[l].shape[2]
        z = (goal[l] - f0[l]).reshape(c_n, -1)
        J = np.stack([js[j][l].reshape(c_n, -1) for j in range(4)], -1)
        for c in range(c_n):
            k = l * c_n + c
            if w[k] == 0:
                continue
            H += w[k] * J[c].T @ J[c] / n
            g += w[k] * J[c].T @ z[c] / n
    return H, g


def prior_cost(env, model, ex, theta, mu, seed):
    obs, _ = env.reset(options={"episode_seed": seed})
    goal = model.pyramid(ex(obs["goal"][None])[0])
    w, lam = np.asarray(theta["w"]), np.asarray(theta["lambda"])
    u, cost = np.zeros(4), 0.0
    while True:
        H, g = weighted_terms(model, w, goal, ex(obs["image"][None])[0])
        s = mu * np.trace(H) / 4
        u = np.clip(np.linalg.solve(H + np.diag(lam) + s * np.eye(4), g + s * u), -1, 1)
        obs, r, term, trunc, _ = env.step(u.astype(np.float32))
        cost -= r
        if term or trunc:
            return cost


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--trpo", type=pathlib.Path, required=True)
    ap.add_argument("what", choices=["prior", "levels"])
    ap.add_argument("--mus", default="0,0.3,1,3,10")
    ap.add_argument("--n", type=int, default=100)
    args = ap.parse_args()
    bundle = vservo.read_servo_bundle(str(args.run))  # model file, features, ...
    task = tomllib.loads((args.run / "config.toml").read_text())["task"]
    ex = open_extractor(bundle["features"], backend="onnxruntime")
    model = vservo.BilinearDynamics.load(bundle["model"])
    trpo = json.loads(args.trpo.read_text())["variants"]["servo"]["checkpoints"][-1]["theta"]
    fqi = json.loads((args.run / "theta-fqi.json").read_text())
    seeds = [VALIDATION_BASE + 200 + i for i in range(args.n)]
    env = vservo.CarFollowEnv(task=task)
    for name, t in [("TRPO-50", trpo), ("FQI", fqi)]:
        if args.what == "prior":
            for mu in [float(m) for m in args.mus.split(",")]:
                c = np.array([prior_cost(env, model, ex, t, mu, s) for s in seeds])
                print(f"{name} mu {mu:g}: {c.mean():.2f} ± {c.std(ddof=1) / np.sqrt(len(c)):.2f}",
                      flush=True)
        else:
            for scales in LEVEL_SCALES:
                w = np.array(t["w"]).reshape(len(scales), -1) * np.array(scales)[:, None]
                # The paper's servo (no window, no feedforward), as prior_cost's.
                r = vservo.evaluate(model, vservo.Theta(list(w.ravel()), t["lambda"]), ex,
                                    seeds=seeds, task=task, progress=False, servo="paper")
                print(f"{name} levels x{scales}: {r.mean:.2f} ± {r.stderr:.2f}", flush=True)


if __name__ == "__main__":
    main()
