"""How well FQI's validation picks among its candidates (issue 22): for runs whose selection
validated each candidate theta on more than the protocol's 10 episodes (`fqi.validation_episodes
= N`, e.g. the `val110` variant of experiments/fqi_variants_table.sh), the candidates are the
same as with 10 (each sampling iteration rolls out the latest theta, whatever the selection), so
one run shows what a 10-episode choice picks and how that choice scores on the other N - 10
episodes, beside the choice the held-out episodes would make and the one all N make.

    .venv/bin/python experiments/selection_study_table.py RUN_DIR... [--json FILE]

Per run: each candidate's mean cost on the first 10 episodes and on the held-out rest; the
iteration each rule picks and its held-out cost; the Spearman correlation of the two
rankings. Nothing here touches the test episodes.
"""
import argparse
import json
import pathlib
import statistics

from scipy.stats import spearmanr

N_SHARED = 10


def run_rows(run: pathlib.Path):
    d = json.loads((run / "results.json").read_text())
    fqi = next(r for r in d["results"] if r["method"] == "fqi")
    cands = [h for h in fqi["fqi_history"] if h["validation"] is not None]
    costs = [h["validation"]["costs"] for h in cands]
    if len(costs[0]) <= N_SHARED:
        raise SystemExit(f"{run}: validated on {len(costs[0])} episodes, no held-out ones")
    first = [statistics.mean(c[:N_SHARED]) for c in costs]
    rest = [statistics.mean(c[N_SHARED:]) for c in costs]
    allm = [statistics.mean(c) for c in costs]
    pick = {k: min(range(len(v)), key=v.__getitem__)
            for k, v in [("first10", first), ("held_out", rest), ("all", allm)]}
    return {
        "run": run.name,
        "iterations": [h["sampling_iter"] for h in cands],
        "first10": first,
        "held_out": rest,
        "n_held_out": len(costs[0]) - N_SHARED,
        "picks": pick,
        "held_out_at_pick": {k: rest[i] for k, i in pick.items()},
        "spearman": spearmanr(first, rest).statistic if len(first) > 2 else float("nan"),
        "test": (fqi["train_cars"]["mean"], fqi["novel_cars"]["mean"]),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=pathlib.Path, nargs="+")
    ap.add_argument("--json", type=pathlib.Path, help="write every run's numbers here")
    args = ap.parse_args()
    rows = [run_rows(r) for r in args.runs]
    print("| run | candidates: first 10 / held-out mean cost | pick on 10 | its held-out cost | "
          "pick on held-out | its held-out cost | pick on all | Spearman (10 vs held-out) | "
          "test at the run's pick (all episodes) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        c = ", ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(r["first10"], r["held_out"]))
        p, h = r["picks"], r["held_out_at_pick"]
        print(f"| {r['run']} | {c} | {p['first10']} | {h['first10']:.2f} | {p['held_out']} | "
              f"{h['held_out']:.2f} | {p['all']} | {r['spearman']:.2f} | "
              f"{r['test'][0]:.2f} / {r['test'][1]:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
