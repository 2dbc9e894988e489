"""The cost-quality table of the resolution modes (issue 21) from a sweep directory of
`fqi sweep --layers ...` (one run per feature spec), and its plot: test cost against the
whole run's wall time, one point per configuration, the Pareto front drawn.

    .venv/bin/python experiments/resolution_table.py runs/res [--plot docs/resolution.png]
        [--extra docs/results/block7.json ...]

`--extra` adds runs measured elsewhere (results.json files, e.g. the dilated rows of an
earlier session). Prints a markdown table; a run's "whole run" is its wall time with the
shared data set's rendering counted in it (as `fqi sweep` reports for the budget).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys


def _stage(r, name):
    return sum(s["seconds"] for s in r.get("stages", []) if s["name"] == name)


def rows(runs, data_build):
    out = []
    for p, r in runs:
        rep = r.get("train_report") or {}
        val = rep.get("val_loss")
        base = rep.get("val_baseline_loss")
        methods = {m["method"]: m for m in r["results"]}
        frames = r["config"]["data"]["trajectories"] * (r["config"]["data"]["steps"] + 1)
        feat_s = _stage(r, "features")
        row = {
            "features": r["config"]["features"],
            "ms_per_frame": 1e3 * feat_s / frames if feat_s else None,
            "train_s": _stage(r, "dynamics training"),
            "val_pct": 100 * val / base if val and base else None,
            "whole_s": r["seconds"] - _stage(r, "dynamics data") + data_build,
            "file": p,
        }
        for k in ("unweighted", "fqi"):
            m = methods.get(k)
            row[k] = (m["train_cars"]["mean"], m["train_cars"]["stderr"],
                      m["novel_cars"]["mean"], m["novel_cars"]["stderr"]) if m else None
        fqi = methods.get("fqi")
        row["fqi_val"] = min((c["mean"] for c in fqi["curve"]), default=None) if fqi else None
        out.append(row)
    return out


def _cost(v):
    return f"{v[0]:.2f} ± {v[1]:.2f} / {v[2]:.2f} ± {v[3]:.2f}" if v else ""


def _s(v):
    return f"{v:.0f}" if v else ""


def table(rs):
    lines = ["| features | ms/frame (features stage) | training s | val loss % no-change | "
             "unweighted train / novel | FQI train / novel | FQI validation | whole run s |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rs:
        lines.append(
            f"| `{r['features']}` | {r['ms_per_frame']:.1f} | {_s(r['train_s'])} | "
            f"{r['val_pct']:.1f} | {_cost(r['unweighted'])} | {_cost(r['fqi'])} | "
            f"{r['fqi_val']:.2f} | {r['whole_s']:.0f} |"
            if r["ms_per_frame"] is not None else
            f"| `{r['features']}` | | {_s(r['train_s'])} | {r['val_pct']:.1f} | "
            f"{_cost(r['unweighted'])} | {_cost(r['fqi'])} | {r['fqi_val']:.2f} | "
            f"{r['whole_s']:.0f} |")
    return "\n".join(lines)


def plot(rs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r["whole_s"] / 60, min(r["fqi"][0], r["unweighted"][0]), r["features"])
           for r in rs if r["fqi"] and r["unweighted"]]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for x, y, name in pts:
        ax.scatter([x], [y], color="tab:blue")
        ax.annotate(name.replace("efficientnet-lite0:", ""), (x, y), fontsize=7,
                    xytext=(3, 3), textcoords="offset points")
    front, best = [], float("inf")
    for x, y, _ in sorted(pts):
        if y < best:
            front.append((x, y))
            best = y
    if front:
        ax.step([p[0] for p in front], [p[1] for p in front], where="post", color="tab:red",
                label="Pareto front")
    ax.set_xscale("log")
    ax.set_xlabel("whole default run, minutes (2-core machine, log scale)")
    ax.set_ylabel("test cost, train cars")
    ax.set_title("learned servo (the lower of unweighted and FQI) against run time", fontsize=9)
    ax.axvline(20, color="gray", ls="--", lw=0.8, label="20-minute budget")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep")
    ap.add_argument("--plot")
    ap.add_argument("--extra", nargs="*", default=[])
    a = ap.parse_args(argv)
    # `fqi sweep` writes OUT/cells/<cell>/ (before 2026-12-20: OUT/<slug>/).
    paths = sorted(glob.glob(os.path.join(a.sweep, "cells", "*", "results.json"))
                   or glob.glob(os.path.join(a.sweep, "*", "results.json")))
    runs = [(p, json.load(open(p))) for p in paths]
    data_build = max((_stage(r, "dynamics data") for _, r in runs), default=0.0)
    rs = rows(runs + [(p, json.load(open(p))) for p in a.extra], data_build)
    print(table(rs))
    if a.plot:
        plot(rs, a.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
