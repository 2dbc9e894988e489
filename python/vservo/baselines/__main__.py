"""``python -m vservo.baselines {opencv,trpo,figure,stress}``: one command per table.

* ``opencv``: IBVS on OpenCV point sources (CSRT and KCF trackers, SIFT, AKAZE, ORB), gain
  selection on the 10 validation trajectories, test on both car sets, with a budget
  (``--budget small``, the default: gains 0.25, 0.5, 1, 1.5, 2 and 20 + 20 test
  trajectories, ~15 minutes here; ``full``: 0.05, 0.1, ..., 2.0 and 100 + 100, about two
  hours of CSRT alone, which runs at ~19 steps/s).
* ``trpo``: the TRPO baselines (servo weights; end to end on position, pixels, deep features)
  with a budget (``--budget small``, the default, or ``full``, the paper's).
* ``figure``: the sample-efficiency figure (test cost against training trajectories, log x)
  from an ``fqi`` run directory's results.json and a ``trpo`` run directory.
* ``stress RUN_DIR``: IBVS on OpenCV tracker boxes (``--trackers kcf,csrt``, gain 1.50 each)
  on the stress conditions of ``fqi stress RUN_DIR``, on the same test episodes; the columns
  ``ibvs-kcf`` / ``ibvs-csrt`` join ``RUN_DIR/stress.json`` and ``stress.md`` (cells already
  there with the same n and gain are kept). CSRT runs at ~19 steps/s: ``--n-test-csrt 10``.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

if not os.environ.get("XDG_RUNTIME_DIR"):  # Mesa's window-system probing complains otherwise
    _d = os.path.join("/tmp", f"vservo-runtime-{os.getuid()}")
    os.makedirs(_d, mode=0o700, exist_ok=True)
    os.environ["XDG_RUNTIME_DIR"] = _d


def _opencv(a: argparse.Namespace) -> None:
    from .experiments import parse_gains, run_opencv

    from .experiments import OPENCV_BUDGETS

    budget = OPENCV_BUDGETS[a.budget]
    gains = parse_gains(a.gains if a.gains is not None else budget["gains"])
    n_test = a.n_test if a.n_test is not None else budget["n_test"]
    run_opencv(a.out, [s.strip() for s in a.sources.split(",") if s.strip()],
               gains, n_test=n_test, n_envs=a.n_envs,
               task={"car_speed": a.car_speed} if a.car_speed is not None else None,
               progress=not a.quiet)
    print(open(os.path.join(a.out, "results.md")).read())


def _trpo(a: argparse.Namespace) -> None:
    from .trpo_experiment import run_trpo

    run_trpo(a.out, budget=a.budget,
             variants=[s.strip() for s in a.variants.split(",") if s.strip()],
             model_path=a.model, run_dir=a.run, layer=a.layer, pixel_size=a.pixel_size, n_envs=a.n_envs,
             seed=a.seed, threads=a.threads, iterations=a.iterations, servo=a.servo,
             progress=not a.quiet)
    print(open(os.path.join(a.out, "results.md")).read())


def _figure(a: argparse.Namespace) -> None:
    from .trpo_experiment import sample_efficiency

    more = []
    for item in a.more_fqi:
        name, sep, path = item.rpartition("=")  # the name may hold "=", the path not
        if not sep:
            raise SystemExit(f"--more-fqi wants NAME=RESULTS_JSON, got {item!r}")
        more.append((name, path))
    text = sample_efficiency(a.fqi, a.trpo, a.out, more_fqi=more)
    print(text)


def _stress(a: argparse.Namespace) -> None:
    from .stress import run_tracker_stress

    trackers = [s.strip() for s in a.trackers.split(",") if s.strip()]
    n_tests = {t: n for t, n in (("kcf", a.n_test_kcf), ("csrt", a.n_test_csrt)) if n is not None}
    conditions = [s.strip() for s in a.conditions.split(",") if s.strip()] if a.conditions else None
    from ..errors import VservoError

    try:
        r = run_tracker_stress(a.run_dir, trackers, n_test=a.n_test, n_tests=n_tests,
                               conditions=conditions, n_envs=a.n_envs, progress=not a.quiet)
    except VservoError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    for t in r["timing"]:
        print(f"{t['method']} {t['condition']}/{t['cars']}: {t['n']} episodes in "
              f"{t['seconds']:.1f} s ({t['seconds_per_episode']:.2f} s/episode)",
              file=sys.stderr)
    print(open(os.path.join(a.run_dir, "stress.md")).read())


def main(argv: Optional[List[str]] = None) -> None:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m vservo.baselines", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    o = sub.add_parser("opencv", help="IBVS on OpenCV point sources")
    o.add_argument("--out", required=True)
    o.add_argument("--sources", default="csrt,kcf,sift,akaze,orb")
    o.add_argument("--budget", choices=["small", "full"], default="small",
                   help="small: 5 gains, 20 + 20 test trajectories; full: the protocol's 40 "
                        "gains (0.05:2.0:0.05), 100 + 100")
    o.add_argument("--gains", default=None,
                   help="lo:hi:step or g1,g2,... (overrides the budget's grid)")
    o.add_argument("--n-test", type=int, default=None,
                   help="test trajectories per car set (overrides the budget's)")
    o.add_argument("--n-envs", type=int, default=16)
    o.add_argument("--car-speed", type=float, default=None)
    o.add_argument("--quiet", action="store_true")
    o.set_defaults(func=_opencv)

    t = sub.add_parser("trpo", help="TRPO baselines")
    t.add_argument("--out", required=True)
    t.add_argument("--budget", choices=["small", "full"], default="small")
    t.add_argument("--variants", default="servo,position,pixels,features")
    t.add_argument("--run", default=None,
                   help="an fqi run directory: the servo variant uses the dynamics model its "
                        "servo.json records")
    t.add_argument("--model", default=None,
                   help="or the dynamics model file of the servo variant")
    t.add_argument("--layer", default="block3", help="EfficientNet-Lite0 layer of 'features'")
    t.add_argument("--pixel-size", type=int, default=None,
                   help="image side the pixel CNN sees (default: the budget's)")
    t.add_argument("--iterations", type=int, default=None,
                   help="override every variant's iterations (smoke runs)")
    t.add_argument("--n-envs", type=int, default=16)
    t.add_argument("--servo", default=None, metavar="SPEC",
                   help="the servo variant's servo spec, e.g. 'window=0.125,feedforward=0.2' "
                        "or 'paper' (keys mode, window, feedforward; a key left out is the "
                        "paper's, 0: none; default: the servo --run serves, the base config's "
                        "with --model)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2, help="torch threads")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_trpo)

    f = sub.add_parser("figure", help="sample-efficiency figure")
    f.add_argument("--fqi", required=True, help="results.json of an `fqi` run directory")
    f.add_argument("--trpo", required=True, nargs="+",
                   help="`trpo` run directories (their variants are drawn together)")
    f.add_argument("--more-fqi", nargs="*", default=[], metavar="NAME=RESULTS_JSON",
                   help="further FQI runs drawn as points (e.g. other FQI variants)")
    f.add_argument("--out", required=True, help="directory for sample_efficiency.png/.md")
    f.set_defaults(func=_figure)

    s = sub.add_parser("stress", help="IBVS on OpenCV trackers on the stress conditions")
    s.add_argument("run_dir", help="an fqi run directory (its stress.json gains the columns)")
    s.add_argument("--trackers", default="kcf,csrt", help="comma-separated: kcf, csrt")
    s.add_argument("--n-test", type=int, default=100,
                   help="test episodes per car set and condition (1..=100)")
    s.add_argument("--n-test-kcf", type=int, default=None, help="KCF's (overrides --n-test)")
    s.add_argument("--n-test-csrt", type=int, default=None, help="CSRT's (overrides --n-test)")
    s.add_argument("--conditions", default=None,
                   help="comma-separated condition names (default: all)")
    s.add_argument("--n-envs", type=int, default=16)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_stress)

    a = p.parse_args(argv)
    a.func(a)


if __name__ == "__main__":
    main(sys.argv[1:])
