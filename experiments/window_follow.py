"""Where should the servo's spatial window sit? (issue 22, docs/results.md "The servo's spatial
window"). An oracle measurement on the held-out validation episodes (validation seeds
1,200..1,299): theta's servo through a numpy copy (experiments/servo_prior_levels.py's terms, with
per-position weights m(p), mean 1 per level, as `vs_dynamics::Window`), its window

* `center`: centred on the image, where the goal shows the car (the servo spec's `window`);
* `car`: centred on the car's current ground-truth box (an oracle tracker);
* `union`: the mean of the two (where the car is and where it should be).

    .venv/bin/python experiments/window_follow.py RUN_DIR --sigma 0.125 [--n 100] [--windows center,car,union]

RUN_DIR gives the model, the features and the task (its servo.json and config.toml); theta = 1
unless --theta FILE (a theta JSON). The `car` and `union` rows see ground truth: they bound what
a window that follows the car could give, they are not a servo that sees images alone.
"""
import argparse
import json
import pathlib
import time
import tomllib

import numpy as np

import vservo
from vservo.baselines.episodes import VALIDATION_BASE
from vservo.features import open_extractor


ALPHA = 1.0


def gauss(h, w, cx, cy, sigma):
    """The window of `vs_dynamics::Window::sqrt_weights`, squared: an h x w map, mean 1."""
    j, i = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    m = np.exp(-((j - cx) ** 2 + ((i - cy) * h / w) ** 2) / (2 * sigma ** 2))
    return m / m.mean() if m.mean() > 0 else np.ones_like(m)


def action(model, w, lam, goal, feat, maps, resid=None, beta=0.0):
    """argmin sum_cl w_cl |z - J u|^2_m / |y| + sum lambda_j u_j^2, clipped (maps[l]: the
    weights m of level l, or None), z = y* - f(y, 0) - beta r (r: the last step's prediction
    residual y_t - f(y_{t-1}, u_{t-1}), the motion the model does not explain, e.g. the
    car's, expected again). Returns (u, f(y, u) per level: the next step's prediction)."""
    f0 = model.predict(feat, [0, 0, 0, 0])
    js = [[a - b for a, b in zip(model.predict(feat, list(e)), f0)] for e in np.eye(4)]
    H, g = np.diag(lam).astype(float), np.zeros(4)
    for l in range(len(f0)):
        c_n, n = f0[l].shape[0], f0[l].shape[1] * f0[l].shape[2]
        m = np.ones(n) if maps[l] is None else maps[l].ravel()
        zl = goal[l] - f0[l] - (beta * resid[l] if resid is not None and beta else 0.0)
        z = zl.reshape(c_n, -1) * m
        J = np.stack([js[j][l].reshape(c_n, -1) for j in range(4)], -1)
        wl = w[l * c_n:(l + 1) * c_n]
        H += np.einsum("c,cpi,cpj->ij", wl, J * m[None, :, None], J) / n
        g += np.einsum("c,cpi,cp->i", wl, J, z) / n
    try:
        u = np.clip(np.linalg.solve(H, g), -1, 1)
    except np.linalg.LinAlgError:
        u = np.zeros(4)
    return u, [a + sum(u[j] * js[j][l] for j in range(4)) for l, a in enumerate(f0)]


def episode(env, model, ex, w, lam, kind, sigma, seed, beta=0.0):
    obs, info = env.reset(options={"episode_seed": seed})
    goal = model.pyramid(ex(obs["goal"][None])[0])
    sizes = [g.shape[1:] for g in goal]
    center = [gauss(h, wd, 0.5, 0.5, sigma) for h, wd in sizes]
    cost, (cx, cy), pred, resid = 0.0, (0.5, 0.5), None, None
    while True:
        if kind == "center":
            maps = center
        else:
            x0, y0, x1, y1 = np.asarray(info["bbox"], float)
            if x1 > x0 and y1 > y0:  # else the car shows no pixel: keep its last centre
                cx = min(max((x0 + x1) / 2 / 128, 0.0), 1.0)
                cy = min(max((y0 + y1) / 2 / 128, 0.0), 1.0)
            car = [gauss(h, wd, cx, cy, sigma) for h, wd in sizes]
            maps = car if kind == "car" else [(a + b) / 2 for a, b in zip(center, car)]
        feat = ex(obs["image"][None])[0]
        if pred is not None and beta:
            # An exponential mean of the residuals (rate ALPHA): the lasting part of the
            # unexplained motion, not one step's model error.
            r = [a - b for a, b in zip(model.pyramid(feat), pred)]
            resid = r if resid is None else [(1 - ALPHA) * a + ALPHA * b
                                             for a, b in zip(resid, r)]
        u, pred = action(model, w, lam, goal, feat, maps, resid, beta)
        obs, r, term, trunc, info = env.step(u.astype(np.float32))
        cost -= r
        if term or trunc:
            return cost


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--sigma", type=float, default=0.125)
    ap.add_argument("--windows", default="center,car,union")
    ap.add_argument("--theta", type=pathlib.Path)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--betas", default="0", help="feedforward of the last prediction residual")
    ap.add_argument("--json", type=pathlib.Path)
    ap.add_argument("--alpha", type=float, default=1.0, help="the residual mean's rate")
    args = ap.parse_args()
    global ALPHA
    ALPHA = args.alpha
    bundle = vservo.read_servo_bundle(str(args.run))  # model file, features, ...
    task = tomllib.loads((args.run / "config.toml").read_text())["task"]
    ex = open_extractor(bundle["features"], backend="onnxruntime")
    model = vservo.BilinearDynamics.load(bundle["model"])
    if args.theta:
        t = json.loads(args.theta.read_text())
        w, lam = np.asarray(t["w"]), np.asarray(t["lambda"])
    else:
        w, lam = np.ones(model.n_cl), np.ones(4)
    seeds = [VALIDATION_BASE + 200 + i for i in range(args.n)]
    env = vservo.CarFollowEnv(task=task)
    out = {}
    print("| window | sigma | beta | held-out validation | median | episodes over 3 | s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for kind in args.windows.split(","):
        for beta in [float(b) for b in args.betas.split(",")]:
            t0 = time.perf_counter()
            c = np.array([episode(env, model, ex, w, lam, kind, args.sigma, s, beta)
                          for s in seeds])
            out[f"{kind} beta {beta:g}"] = c.tolist()
            print(f"| {kind} | {args.sigma:g} | {beta:g} | {c.mean():.2f} ± "
                  f"{c.std(ddof=1) / np.sqrt(len(c)):.2f} | {np.median(c):.2f} | {(c > 3).sum()} "
                  f"| {time.perf_counter() - t0:.0f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"sigma": args.sigma, "costs": out}, indent=1))


if __name__ == "__main__":
    main()
