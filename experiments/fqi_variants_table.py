"""Summarise `experiments/fqi_variants_table.sh OUT ...`: one row per variant, the mean over
its seeds of FQI's test cost (train / novel cars), its validation cost at the chosen theta, and
the trajectories it used (training rollouts + validation rollouts), with each seed's values.

    .venv/bin/python experiments/fqi_variants_table.py OUT [--json FILE]   (FILE: every seed's numbers)
"""
import argparse
import json
import pathlib
import re
import statistics

import vservo


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=pathlib.Path)
    ap.add_argument("--json", type=pathlib.Path, help="write every seed's numbers here")
    args = ap.parse_args()
    groups = {}
    for res in sorted(args.out.glob("*-seed*/results.json")):
        m = re.fullmatch(r"(.+)-seed(\d+)", res.parent.name)
        d = json.loads(res.read_text())
        fqi = next(r for r in d["results"] if r["method"] == "fqi")
        # The protocol's choice and FQI's per-iteration diagnostics, from Rust (what
        # `fqi diagnose` prints; it also writes the run's fqi-diagnostics.png).
        rows = vservo.diagnose(str(res.parent))["rows"]
        chosen = next(i for i, r in enumerate(rows) if r["chosen"])
        val = rows[chosen]["validation"]
        val = float("nan") if val is None else val
        groups.setdefault(m.group(1), []).append({
            "seed": int(m.group(2)),
            "train": fqi["train_cars"]["mean"],
            "novel": fqi["novel_cars"]["mean"],
            "val": val,
            "chosen": chosen,
            "n": fqi["training_trajectories"],
            "v": fqi.get("selection_trajectories", 0),
            "seconds": fqi["seconds"],
            "diag": [r["diagnostics"] for r in rows if r["diagnostics"]],
            # The dynamics model the run used (variants nf*/wd* train their own).
            # (None where the run reused a cached model: another seed's run trained it.)
            "model_val_pct": None if d["train_report"] is None
            else 100 * d["train_report"]["val_loss"] / d["train_report"]["val_baseline_loss"],
            "theta1_val": rows[0]["validation"],
        })
    print("| variant | seeds | FQI train / novel (mean over seeds) | per seed train / novel | "
          "validation at the chosen theta (— : selected on rollouts) | chosen iteration | trajectories (learn + select) | "
          "s per run |")
    print("| --- | ---: | ---: | --- | ---: | --- | ---: | ---: |")
    for name, rows in groups.items():
        rows.sort(key=lambda r: r["seed"])
        t = statistics.mean(r["train"] for r in rows)
        n = statistics.mean(r["novel"] for r in rows)
        per = ", ".join(f"{r['train']:.2f} / {r['novel']:.2f}" for r in rows)
        vals = [r["val"] for r in rows if r["val"] == r["val"]]
        val = f"{statistics.mean(vals):.2f}" if vals else "—"
        ch = ", ".join(str(r["chosen"]) for r in rows)
        traj = f"{rows[0]['n']} + {rows[0]['v']}"
        sec = statistics.mean(r["seconds"] for r in rows)
        print(f"| {name} | {len(rows)} | {t:.2f} / {n:.2f} | {per} | {val} | {ch} | {traj} | "
              f"{sec:.0f} |")

    if args.json:
        args.json.write_text(json.dumps(groups, indent=1))
    print()
    print("Diagnostics (`fqi diagnose`), mean over seeds and sampling iterations:")
    print()
    print("| variant | failure share of squared Bellman error | action share of Var Q | "
          "MC correlation | alpha |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, rows in groups.items():
        d = [x for r in rows for x in r["diag"]]
        if not d:
            continue

        def m(k):
            return statistics.mean(x[k] for x in d)

        print(f"| {name} | {100 * m('bellman_failure_share'):.0f}% | "
              f"{100 * m('action_share'):.1f}% | {m('mc_correlation'):.3f} | {m('alpha'):.2f} |")

    print()
    print("Dynamics models (the one each variant's runs used):")
    print()
    print("| variant | dynamics val. loss, % of no-change | validation at theta = 1 |")
    print("| --- | ---: | ---: |")
    for name, rows in groups.items():
        pct = next((r["model_val_pct"] for r in rows if r["model_val_pct"] is not None), None)
        v1 = rows[0]["theta1_val"]
        print(f"| {name} | {'—' if pct is None else f'{pct:.1f}'} | "
              f"{'—' if v1 is None else f'{v1:.2f}'} |")


if __name__ == "__main__":
    main()
