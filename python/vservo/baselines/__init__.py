"""The paper's baselines that run in Python (SPEC 6; issue 9), beside the Rust ground-truth
IBVS/PBVS baselines of ``cargo run --release --bin baselines``:

* :mod:`vservo.baselines.opencv` (the ``cv`` extra): IBVS, the Rust law, on OpenCV point
  sources: a tracker's box (CSRT) and ORB / SIFT / AKAZE keypoints matched to the goal image.
* :mod:`vservo.baselines.trpo` (the ``rl`` extra): sb3-contrib's TRPO on the servo's weights
  (the servo's solve in torch, :mod:`vservo.baselines.servo_torch`) and end to end (ground-truth
  position MLP, pixel CNN, deep-feature CNN).
* :mod:`vservo.baselines.episodes`: batched episodes of a Python policy with the project's
  fixed validation and test seeds.
* :mod:`vservo.baselines.experiments`: the tables, the sample-efficiency figure and the
  command line, ``python -m vservo.baselines {opencv,trpo,figure} --out DIR``.
* :mod:`vservo.baselines.stress` (the ``cv`` extra): IBVS on OpenCV trackers (KCF, CSRT) on
  the stress conditions of ``fqi stress``, merged into the run's stress report
  (``python -m vservo.baselines stress RUN_DIR``).

Submodules import their extras lazily: ``import vservo.baselines`` needs neither OpenCV nor
torch.
"""

from .episodes import (
    BatchPolicy,
    Episode,
    EpisodeResult,
    RunStats,
    Step,
    mean_stderr,
    run_episodes,
    test_episodes,
    validation_episodes,
)

__all__ = [
    "BatchPolicy",
    "Episode",
    "EpisodeResult",
    "RunStats",
    "Step",
    "mean_stderr",
    "run_episodes",
    "test_episodes",
    "validation_episodes",
]
