"""The TRPO table and the sample-efficiency figure (issue 9).

``run_trpo`` trains each TRPO variant of :mod:`vservo.baselines.trpo` with a budget, tests it
at checkpoints on the 100 + 100 test trajectories and writes ``results.json`` / ``results.md``
into a run directory (resumable per variant). ``sample_efficiency`` draws test cost against
training trajectories (log x) for FQI and CEM (from an ``fqi`` run directory's results.json)
and every TRPO variant, and states the paper's ">100x" comparison from our numbers.
"""

from __future__ import annotations

import os
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .. import _core
from ..errors import InvalidInputError
from . import episodes as ep
from .experiments import _read_json, _write_json, fmt

#: Iterations of 4,000 samples per variant. "full": the paper's (50 for the servo weights,
#: 500 end to end). "small": what fits in about two hours on 2 shared cores.
BUDGETS: Dict[str, Dict[str, int]] = {
    "small": {"servo": 50, "position": 50, "pixels": 20, "features": 10},
    "full": {"servo": 50, "position": 500, "pixels": 500, "features": 500},
}
#: Side of the images the pixel CNN sees per budget (the 32x32 block means are the pixel
#: features the pixel servo uses; 128 is the camera image).
PIXEL_SIZE = {"small": 32, "full": 32}


def bundled_servo(run_dir: str) -> Dict[str, Any]:
    """The servo an ``fqi`` run directory serves, as its ``servo.json`` records it
    (``vservo._core.read_servo_bundle``: ``model``, the model file's path; ``servo``, its
    spec as a dict; ``features``, ``method``, ``theta``, ...)."""
    if not os.path.isfile(os.path.join(run_dir, "servo.json")):
        raise InvalidInputError(
            f"{os.path.join(run_dir, 'servo.json')} not found: pass the run directory of an "
            "`fqi` run that evaluated a servo")
    return _core.read_servo_bundle(run_dir)


def recorded_servo(config: Dict[str, Any]) -> Dict[str, Any]:
    """The servo spec a TRPO result's ``config`` records: ``servo`` (a dict, results since
    2026-12-24) or, in earlier files, the keys ``servo_window`` (a sigma) and
    ``servo_feedforward`` (a rate), absent or None for none (the paper's servo)."""
    spec = config.get("servo")
    if isinstance(spec, dict):
        return spec
    return {"mode": "clip", "window": config.get("servo_window") or 0.0,
            "feedforward": config.get("servo_feedforward") or 0.0}


def _number(v: Any, key: str) -> float:
    """A spec's window sigma / feedforward rate, given short (a number) or in full (a dict)."""
    if isinstance(v, dict):
        v = v.get(key)
    return float(v or 0.0)


def servo_settings(spec: Dict[str, Any]) -> Tuple[str, float, float]:
    """(mode, window sigma, feedforward rate) of a servo spec dict (0.0: none)."""
    return (str(spec.get("mode", "clip")), _number(spec.get("window"), "sigma"),
            _number(spec.get("feedforward"), "rate"))


def _features_for(kind: str, threads: int):
    if kind == "pixels":
        return None
    from ..features import EfficientNetLite0

    if not kind.startswith("efficientnet-lite0:"):
        raise InvalidInputError(f"no feature callable for {kind!r}")
    return EfficientNetLite0(kind.split(":", 1)[1], backend="auto", threads=threads)


def _strip(result: Any) -> Dict[str, Any]:
    d = result.to_json()
    d["extra"] = {k: v for k, v in d.get("extra", {}).items()
                  if isinstance(v, (int, float, str, list, dict, type(None)))}
    return d


def run_trpo(out: str, budget: str = "small", variants: Sequence[str] = ("servo", "position",
             "pixels", "features"), model_path: Optional[str] = None,
             run_dir: Optional[str] = None, layer: str = "block3",
             pixel_size: Optional[int] = None, n_envs: int = 16, seed: int = 0, threads: int = 2,
             iterations: Optional[int] = None, task: Optional[Dict[str, Any]] = None,
             servo: Optional[Union[str, Dict[str, Any]]] = None,
             progress: bool = True) -> Dict[str, Any]:
    """Train and test each TRPO variant; writes ``out/results.json`` and ``out/results.md``.
    The servo variant acts through the dynamics model of ``run_dir`` (an ``fqi`` run
    directory: the model its servo.json records) or of ``model_path``, as servo spec
    ``servo`` says (a str or a dict, see "The servo spec" in :mod:`vservo`; None: the spec of
    the servo ``run_dir`` serves, the base config's with ``model_path``). A variant already
    in ``out/results.json`` with the same iterations (and, for the servo, the same spec) is
    kept."""
    import torch

    from . import trpo

    if budget not in BUDGETS:
        raise InvalidInputError(f"budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
    torch.set_num_threads(threads)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "results.json")
    res = _read_json(path) or {}
    if res.get("budget") != budget:
        res = {}
    res["budget"] = budget
    done = res.setdefault("variants", {})
    size = pixel_size or PIXEL_SIZE[budget]
    for v in variants:
        if v not in trpo.VARIANTS:
            raise InvalidInputError(f"unknown variant {v!r}; offered: {', '.join(trpo.VARIANTS)}")
        iters = iterations or BUDGETS[budget][v]
        spec: Optional[Dict[str, Any]] = None
        model = None
        if v == "servo":
            if model_path and run_dir:
                raise InvalidInputError("pass a run directory or a model file, not both")
            bundle = bundled_servo(run_dir) if run_dir else None
            mp = model_path or (bundle["model"] if bundle else None)
            if mp is None:
                raise InvalidInputError(
                    "no dynamics model for the servo variant: pass --run DIR (an fqi run "
                    "directory) or --model FILE; make one with `cargo run --release --bin fqi "
                    "-- --config configs/paper.toml --out runs/pixels`")
            model = _core.BilinearDynamics.load(mp)
            # Given: that spec; else the served servo's with --run, the base config's with
            # --model. Resolved (every key), to compare with what a finished run recorded.
            spec = trpo.resolve_servo(model, servo if servo is not None
                                      else bundle["servo"] if bundle else None)
        if (v in done and done[v]["config"]["iterations"] == iters
                and (v != "servo" or recorded_servo(done[v]["config"]) == spec)):
            if progress:
                print(f"[trpo] {v}: kept from {path}", flush=True)
            continue
        cfg = trpo.TrpoConfig(iterations=iters, n_envs=n_envs, seed=seed, pixel_size=size,
                              task=task, servo=spec)
        kw: Dict[str, Any] = {}
        info: Dict[str, Any] = {}
        if v == "servo":
            assert model is not None
            kind = model.feature_kind
            kw["model"] = model
            kw["features"] = _features_for(kind, threads)
            info = {"model": mp, "feature_kind": kind, "servo": spec}
        elif v == "features":
            from ..features import EfficientNetLite0

            kw["features"] = EfficientNetLite0(layer, backend="auto", threads=threads)
            info = {"feature_kind": kw["features"].kind}
        elif v == "pixels":
            info = {"pixel_size": size}
        t0 = time.perf_counter()
        r = trpo.train(v, cfg, progress=progress, **kw)
        pol, builder_fn = r.extra["policy"], r.extra["builder_fn"]
        rate = _rate(lambda: trpo.SB3BatchPolicy(pol, builder_fn()), task)
        d = _strip(r)
        d["info"] = info
        d["rate"] = rate
        d["seconds"] = time.perf_counter() - t0
        done[v] = d
        _write_json(path, res)
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write(trpo_markdown(res))
    return res


def _rate(make, task) -> Dict[str, float]:
    r = ep.run_episodes(make(), ep.validation_episodes()[:1], n_envs=1, task=task)
    return {"policy_steps_per_s": r.policy_rate, "loop_steps_per_s": r.loop_rate,
            "steps": r.steps}


def _checkpoint(d: Dict[str, Any], iteration: int) -> Optional[Dict[str, Any]]:
    for c in d["checkpoints"]:
        if c["iteration"] == iteration:
            return c
    return None


def table_rows(res: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The rows of the TRPO table: the servo-weights run after 2 iterations and at its end,
    then each end-to-end run at its end."""
    rows = []
    for v, d in res.get("variants", {}).items():
        iters = d["config"]["iterations"]
        kind = d.get("info", {}).get("feature_kind")
        if v == "servo":
            picks = [2, iters] if iters > 2 else [iters]
        else:
            picks = [iters]
        for it in picks:
            c = _checkpoint(d, it)
            if c is None:
                continue
            if v == "servo":
                mode, sigma, rate = servo_settings(recorded_servo(d["config"]))
                win = f", servo window {sigma:g}" if sigma else ""
                win += f", feedforward {rate:g}" if rate else ""
                win += f", {mode} mode" if mode != "clip" else ""
                label = f"{kind} feature dynamics + TRPO{win}, {it} iterations"
            elif v == "features":
                label = f"TRPO end to end: {kind} features (CNN), {it} iterations"
            elif v == "pixels":
                label = (f"TRPO end to end: raw pixels {d['config']['pixel_size']}x"
                         f"{d['config']['pixel_size']} (CNN), {it} iterations")
            else:
                label = f"TRPO end to end: ground-truth car position (MLP), {it} iterations"
            rows.append({"variant": v, "label": label, "iteration": it, **c,
                         "rate": d.get("rate", {}), "seconds": d.get("seconds")})
    return rows


def trpo_markdown(res: Dict[str, Any]) -> str:
    """The TRPO table (samples and trajectories used) and the checkpoints of each run."""
    lines = [
        f"### TRPO baselines (`python -m vservo.baselines trpo --budget {res['budget']}`)",
        "",
        "| method | training trajectories (samples) | train cars | novel cars | policy steps/s "
        "(1 task) | wall time |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in table_rows(res):
        rate = r["rate"].get("policy_steps_per_s")
        lines.append(f"| {r['label']} | {r['trajectories']} ({r['samples']}) | "
                     f"{fmt(r['train'])} | {fmt(r['novel'])} | "
                     f"{rate:.0f} | {r['seconds'] / 60:.0f} min |")
    lines += [
        "",
        "Cells: mean ± standard error of the trajectory cost over the 100 test trajectories of "
        "each car set (the seeds of every other table). Trajectories: training episodes that "
        "gave at least one of the samples (4,000 per iteration; episodes end early when the car "
        "is lost); the 10 validation trajectories per iteration (learning curve) and the test "
        "trajectories are not counted. Policy steps/s: observation (features included) and the "
        "deterministic policy, one task. Wall time: training, validation and tests of the run.",
        "",
        "Checkpoints (test cost after k iterations):",
        "",
        "| variant | iteration | trajectories | samples | train cars | novel cars |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for v, d in res.get("variants", {}).items():
        for c in d["checkpoints"]:
            lines.append(f"| {v} | {c['iteration']} | {c['trajectories']} | {c['samples']} | "
                         f"{fmt(c['train'])} | {fmt(c['novel'])} |")
    lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The sample-efficiency figure.


def _selection_trajectories(fqi_json: Dict[str, Any], m: Dict[str, Any]) -> int:
    """The validation trajectories a method ran to select its result; results.json records
    them (``selection_trajectories``) since 2026-12-18; for older files they follow from the
    config: one validation of the protocol's episodes per validated theta."""
    if "selection_trajectories" in m:
        return int(m["selection_trajectories"])
    n_val = int(_core.protocol_seeds()["n_validation"])
    cfg = fqi_json.get("config", {})
    if m["method"] == "fqi":
        return (int(cfg.get("fqi", {}).get("sampling_iters", 2)) + 1) * n_val
    if m["method"] in ("cem", "cem-unweighted"):
        return (int(cfg.get("cem", {}).get("iterations", 15)) + 1) * n_val
    return 0


def _fqi_methods(fqi_json: Dict[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Each method's test costs and the trajectories it used to learn and to select."""
    out = {}
    for m in fqi_json.get("results", []):
        n = m.get("training_trajectories", m.get("trajectories"))
        v = _selection_trajectories(fqi_json, m) if n else 0
        out[m["method"]] = {"trajectories": n + v, "learn": n, "select": v,
                            "train": m["train_cars"], "novel": m["novel_cars"]}
    return out


def merged_trpo_results(trpo_dirs: Sequence[str]) -> Dict[str, Any]:
    """The variants of several ``trpo`` run directories (e.g. variants run in parallel
    processes, each in its own directory) as one results dict. A variant in two directories
    is an error: which one to draw would be a guess."""
    merged: Dict[str, Any] = {"budget": None, "variants": {}}
    budgets = []
    for d in trpo_dirs:
        res = _read_json(os.path.join(d, "results.json"))
        if res is None:
            raise InvalidInputError(f"{d}/results.json not found")
        budgets.append(res.get("budget"))
        for v, r in res.get("variants", {}).items():
            # A servo run under a spatial window (or a feedforward) is a servo of its own
            # (drawn beside the paper's).
            if v == "servo":
                _mode, sigma, rate = servo_settings(recorded_servo(r.get("config", {})))
                v = (f"servo-window-{sigma:g}" if sigma else v) + (f"-ff-{rate:g}" if rate else "")
            if v in merged["variants"]:
                raise InvalidInputError(f"TRPO variant {v!r} is in more than one of {trpo_dirs}")
            merged["variants"][v] = r
    merged["budget"] = budgets[0] if len(set(budgets)) == 1 else ",".join(map(str, budgets))
    return merged


def sample_efficiency(fqi_results: str, trpo_dir: Any, out: str,
                      more_fqi: Sequence[Any] = ()) -> str:
    """Draw ``out/sample_efficiency.png`` (test cost against training trajectories, log x,
    train and novel cars) and write ``out/sample_efficiency.md`` (the numbers and the ">100x"
    statement); returns the markdown. ``trpo_dir``: a ``trpo`` run directory, or a list of
    them (see :func:`merged_trpo_results`). ``more_fqi``: (name, results.json) pairs of
    further FQI runs, each drawn as one point at its learn + select count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fqi = _read_json(fqi_results)
    if fqi is None:
        raise InvalidInputError(f"{fqi_results} not found")
    trpo_res = merged_trpo_results([trpo_dir] if isinstance(trpo_dir, str) else trpo_dir)
    meth = _fqi_methods(fqi)
    more = []
    for name, path in more_fqi:
        d = _read_json(path)
        if d is None:
            raise InvalidInputError(f"{path} not found")
        m = _fqi_methods(d)
        if "fqi" not in m:
            raise InvalidInputError(f"{path} has no FQI result")
        more.append((name, m))
    kind = fqi.get("config", {}).get("features", "?")
    os.makedirs(out, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(16, 4.6), sharey=True)
    colors = {"servo": "tab:orange", "position": "tab:green", "pixels": "tab:purple",
              "features": "tab:brown"}
    # Each TRPO variant is labelled with the features it ran on (the servo's dynamics may
    # differ from the FQI run's).
    variants = trpo_res.get("variants", {})

    def _kind_of(v: str) -> str:
        return str(variants.get(v, {}).get("info", {}).get("feature_kind", "deep"))

    def _servo_name(v: str) -> str:
        _mode, sigma, rate = servo_settings(recorded_servo(variants[v].get("config", {})))
        parts = [f"window {sigma:g}"] if sigma else []
        parts += [f"feedforward {rate:g}"] if rate else []
        return f"{_kind_of(v)} dynamics + TRPO (servo weights, {', '.join(parts)})"

    for v in variants:
        if v.startswith("servo-"):
            colors[v] = "tab:olive" if "-ff-" not in v else "tab:cyan"
    names = {v: _servo_name(v) for v in variants if v.startswith("servo-")}
    names |= {"servo": f"{_kind_of('servo')} dynamics + TRPO (servo weights)",
             "position": "TRPO: ground-truth position (MLP)",
             "pixels": "TRPO: raw pixels (CNN)",
             "features": f"TRPO: {_kind_of('features')} features (CNN)"}
    for ax, cs in zip(axes, ep.CAR_SETS):
        for key, label, style in (("fqi", f"FQI ({kind})", dict(color="tab:red", marker="*",
                                                                  ms=14)),
                                  ("cem-unweighted", "unweighted features + CEM",
                                   dict(color="tab:blue", marker="s", ms=8)),
                                  ("cem", "weighted features + CEM",
                                   dict(color="tab:cyan", marker="D", ms=7))):
            if key in meth and meth[key]["trajectories"]:
                m = meth[key]
                ax.errorbar([m["trajectories"]], [m[cs]["mean"]], yerr=[m[cs]["stderr"]],
                            linestyle="none", capsize=3, label=label, **style)
        markers = "^vP<>X"
        for k, (name, methods) in enumerate(more):
            m = methods["fqi"]
            ax.errorbar([m["trajectories"]], [m[cs]["mean"]], yerr=[m[cs]["stderr"]],
                        linestyle="none", capsize=3, marker=markers[k % len(markers)], ms=8,
                        color="tab:pink", label=f"FQI, {name}")
        for key, label, ls in (("unweighted", "unweighted servo (0 trajectories)", "--"),
                               ("zero", "zero action", ":")):
            if key in meth:
                ax.axhline(meth[key][cs]["mean"], color="gray", linestyle=ls, label=label)
        for v, d in trpo_res.get("variants", {}).items():
            cps = sorted(d["checkpoints"], key=lambda c: c["trajectories"])
            x = [c["trajectories"] for c in cps]
            y = [c[cs]["mean"] for c in cps]
            e = [c[cs]["stderr"] for c in cps]
            ax.errorbar(x, y, yerr=e, color=colors.get(v), marker="o", ms=4, capsize=2,
                        label=names.get(v, v))
        ax.set_xscale("log")
        ax.set_xlabel("trajectories used to learn and to select (log scale)")
        ax.set_title(f"test cost, {cs} cars (100 trajectories)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean trajectory cost ± s.e. (lower is better)")
    # Outside the axes: the points sit where an inside legend would hide them.
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    png = os.path.join(out, "sample_efficiency.png")
    fig.savefig(png, dpi=120, bbox_inches="tight")
    plt.close(fig)
    text = _efficiency_text(meth, trpo_res, kind, png)
    for name, m in more:
        r = m["fqi"]
        text += (f"FQI, {name}: {r['trajectories']} trajectories ({r['learn']} training + "
                 f"{r['select']} validation rollouts), test cost {fmt(r['train'])} / "
                 f"{fmt(r['novel'])}.\n")
    with open(os.path.join(out, "sample_efficiency.md"), "w") as fh:
        fh.write(text)
    return text


def _efficiency_text(meth: Dict[str, Any], trpo_res: Dict[str, Any], kind: str,
                     png: str) -> str:
    lines = [f"### Sample efficiency ({png})", ""]
    if "fqi" not in meth:
        return "\n".join(lines + ["No FQI result in the fqi run directory.", ""])
    f = meth["fqi"]
    nf = f["trajectories"]
    lines.append(f"FQI ({kind}): {nf} trajectories ({f['learn']} training rollouts + "
                 f"{f['select']} validation rollouts), test cost {fmt(f['train'])} (train "
                 f"cars), {fmt(f['novel'])} (novel cars). TRPO's counts are its training "
                 f"rollouts: it reports fixed iterations, selecting nothing by validation.")
    for key in ("cem-unweighted", "cem"):
        if key in meth:
            m = meth[key]
            lines.append(f"{key}: {m['trajectories']} trajectories ({m['trajectories'] / nf:.0f}x "
                         f"FQI's), test cost {fmt(m['train'])} / {fmt(m['novel'])}.")
    for v, d in trpo_res.get("variants", {}).items():
        cps = sorted(d["checkpoints"], key=lambda c: c["trajectories"])
        if not cps:
            continue
        last = cps[-1]
        reach = [c for c in cps if c["train"]["mean"] <= f["train"]["mean"]]
        s = (f"TRPO {v}: after {last['iteration']} iterations, {last['trajectories']} "
             f"trajectories ({last['trajectories'] / nf:.0f}x FQI's), test cost "
             f"{fmt(last['train'])} (train cars; {last['train']['mean'] / f['train']['mean']:.2f}x"
             f" FQI's) and {fmt(last['novel'])} (novel cars). ")
        if reach:
            c = reach[0]
            s += (f"It first matched FQI's train-car cost at {c['trajectories']} trajectories "
                  f"({c['trajectories'] / nf:.0f}x).")
        else:
            s += "It never matched FQI's train-car test cost within its budget."
        lines.append(s)
    lines.append("")
    return "\n".join(lines)
