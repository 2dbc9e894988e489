"""Which features on the main job's servo (issue 38): the layer-by-resolution table of a
`fqi sweep --layers ...` directory flown with the base config's servo (window 0.125,
feedforward 0.2), with each layer's novel / train-car ratio, optionally the held-out
validation grid of `experiments/fixed_thetas_table.py --json` per layer, and the cost-quality
plot with the paper's servo's runs (no window, no feedforward) as a second series.

    .venv/bin/python experiments/layer_table.py runs/layers38 [runs/layers38c ...]
        [--grid docs/results/layers/grid-*.json] [--paper docs/results/resolution-sweep.json ...]
        [--plot docs/resolution.png] [--json docs/results/layers/table.json]

A `--grid` file is named `grid-<layer>.json` (`<layer>` the feature spec with `:` and `@`
written `-`, e.g. `grid-efficientnet-lite0-block3-os8.json`) and holds fixed_thetas_table.py's keys (`theta = 1 @ W ff F`): the table
then shows the held-out validation of the base config's servo and of the best (window,
feedforward) on that grid. `--paper` takes results.json files or sweep JSONs ({"runs": [...]})
of the paper's servo. A run's "whole run" is its wall time with the shared data set's
rendering counted in it once (as `fqi sweep` counts it for the budget).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys


def _stage(r, name):
    return sum(s["seconds"] for s in r.get("stages", []) if s["name"] == name)


def _cost(m, cars):
    return (m[cars]["mean"], m[cars]["stderr"]) if m else None


def row(r, data_build):
    rep = r.get("train_report") or {}
    val, base = rep.get("val_loss"), rep.get("val_baseline_loss")
    methods = {m["method"]: m for m in r["results"]}
    frames = r["config"]["data"]["trajectories"] * (r["config"]["data"]["steps"] + 1)
    feat_s = _stage(r, "features")
    unw, fqi = methods.get("unweighted"), methods.get("fqi")
    best = min((m for m in (unw, fqi) if m), key=lambda m: m["train_cars"]["mean"], default=None)
    out = {
        "features": r["config"]["features"],
        "servo": r["config"].get("servo"),
        "ms_per_frame": 1e3 * feat_s / frames if feat_s else None,
        "train_s": _stage(r, "dynamics training"),
        "val_pct": 100 * val / base if val and base else None,
        "whole_s": r["seconds"] - _stage(r, "dynamics data") + data_build,
        "unweighted": {c: _cost(unw, c) for c in ("train_cars", "novel_cars")},
        "fqi": {c: _cost(fqi, c) for c in ("train_cars", "novel_cars")},
        "fqi_val": min((c["mean"] for c in fqi["curve"]), default=None) if fqi else None,
        "fqi_kept_start": bool(fqi and unw and fqi["train_cars"]["mean"]
                               == unw["train_cars"]["mean"]
                               and fqi["novel_cars"]["mean"] == unw["novel_cars"]["mean"]),
        "best_train": best["train_cars"]["mean"] if best else None,
    }
    if unw:
        out["novel_over_train"] = unw["novel_cars"]["mean"] / unw["train_cars"]["mean"]
    return out


def load_runs(paths):
    runs = []
    for p in paths:
        d = json.load(open(p))
        runs.extend(d["runs"] if "runs" in d else [d])
    return runs


def grid_cols(path):
    g = json.load(open(path))
    base = g.get("theta = 1 @ 0.125 ff 0.2")
    best_key = min(g, key=lambda k: g[k]["mean"])
    return {
        "base_val": (base["mean"], base["stderr"]) if base else None,
        "best_key": best_key.replace("theta = 1 @ ", "window "),
        "best_val": (g[best_key]["mean"], g[best_key]["stderr"]),
    }


def _f(v, fmt="{:.2f}"):
    return fmt.format(v) if v is not None else ""


def _pm(v):
    return f"{v[0]:.2f} ± {v[1]:.2f}" if v else ""


def table(rs, grids):
    head = ("| features | ms/frame | training s | val loss % no-change | theta = 1 train "
            "| novel | novel / train | FQI kept theta = 1 | held-out val., base servo "
            "| best on the grid (held-out val.) | whole run s |")
    lines = [head, "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | --- | ---: |"]
    for r in rs:
        g = grids.get(r["features"], {})
        best = f"{g['best_key']}: {_pm(g['best_val'])}" if g else ""
        lines.append(
            f"| `{r['features']}` | {_f(r['ms_per_frame'], '{:.1f}')} | "
            f"{_f(r['train_s'], '{:.0f}')} | {_f(r['val_pct'], '{:.1f}')} | "
            f"{_pm(r['unweighted']['train_cars'])} | {_pm(r['unweighted']['novel_cars'])} | "
            f"{_f(r.get('novel_over_train'))} | {'yes' if r['fqi_kept_start'] else 'no'} | "
            f"{_pm(g.get('base_val'))} | {best} | {r['whole_s']:.0f} |")
    return "\n".join(lines)


def _front(pts):
    front, best = [], float("inf")
    for x, y, _ in sorted(pts):
        if y < best:
            front.append((x, y))
            best = y
    return front


def plot(series, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for (label, rs), color in zip(series, ("tab:blue", "tab:gray")):
        pts = [(r["whole_s"] / 60, r["best_train"], r["features"]) for r in rs
               if r["best_train"] is not None]
        for x, y, name in pts:
            ax.scatter([x], [y], color=color, s=18)
            ax.annotate(name.replace("efficientnet-lite0:", ""), (x, y), fontsize=6.5,
                        color=color, xytext=(3, 3), textcoords="offset points")
        front = _front(pts)
        if front:
            ax.step([p[0] for p in front], [p[1] for p in front], where="post", color=color,
                    ls="-" if color == "tab:blue" else "--", label=f"{label}: Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("whole run, minutes (100 data trajectories, 2-core machine, log scale)")
    ax.set_ylabel("test cost, train cars (log scale)")
    ax.set_title("the learned servo (the lower of unweighted and FQI) against run time",
                 fontsize=9)
    ax.axvline(20, color="black", ls=":", lw=0.8, label="20-minute budget")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="+", help="fqi sweep directories (their cells together)")
    ap.add_argument("--grid", nargs="*", default=[])
    ap.add_argument("--paper", nargs="*", default=[])
    ap.add_argument("--plot")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    cells = (p for d in a.sweep for p in glob.glob(os.path.join(d, "cells", "*", "results.json")))
    paths = sorted(cells, key=lambda p: os.path.basename(os.path.dirname(p)))  # layer order
    runs = load_runs(paths)
    data_build = max((_stage(r, "dynamics data") for r in runs), default=0.0)
    rs = [row(r, data_build) for r in runs]
    grids = {}
    for p in a.grid:
        name = os.path.basename(p)[len("grid-"):-len(".json")]
        name = name.replace("efficientnet-lite0-", "efficientnet-lite0:", 1)
        for mode in ("native", "os8"):
            if name.endswith("-" + mode):
                name = name[: -len(mode) - 1] + "@" + mode
        grids[name] = grid_cols(p)
    print(table(rs, grids))
    paper_runs = load_runs(a.paper)
    paper_build = max((_stage(r, "dynamics data") for r in paper_runs), default=0.0)
    paper = [row(r, paper_build) for r in paper_runs]
    if a.plot:
        plot([("the main job's servo", rs), ("the paper's servo", paper)], a.plot)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rs, "grids": grids, "paper_rows": paper}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
