"""Peak memory of training the dynamics on a conv4_3-sized data set (issue 8, "Scale"):
512 channels x 32x32 (+ the 16x16 and 8x8 levels pooled on the fly) for every frame of the
default 100 x 100-step data set (10,100 frames), as float16 (the default for deep features)
or float32.

The features are random normals from a callable with VGG16 conv4_3's shape (512 x 32 x 32):
the storage and the training kernel do not depend on the values, and VGG16's ImageNet weights
are not obtainable on this machine (computing real dilated-VGG16 features of 10,100 frames on
2 CPU cores would also take most of an hour). Prints the data set's feature bytes, the peak
resident memory after computing the features and after a few Adam iterations, and the time
per iteration.

Run: .venv/bin/python benches/train_memory.py [--trajectories 100] [--iterations 5] [--dtype f16]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

import vservo


class RandomConv43:
    """Random float32 features shaped like VGG16 conv4_3 at 32x32."""

    kind = "random:512"
    fingerprint = "random-normal-seeded-by-batch-start"
    channels = 512

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        rng = np.random.default_rng(self.calls)
        return rng.standard_normal((images.shape[0], 512, 32, 32), dtype=np.float32)


def peak_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--dtype", choices=["f16", "f32"], default="f16")
    a = ap.parse_args()

    t = time.perf_counter()
    data = vservo.generate_dynamics_data(trajectories=a.trajectories, steps=a.steps,
                                         progress=False)
    frames = data.n_traj * (data.horizon + 1)
    print(f"data: {data.n_traj} x {data.horizon} steps, {frames} frames, "
          f"{time.perf_counter() - t:.0f} s; peak {peak_gib():.2f} GiB")
    t = time.perf_counter()
    data = data.with_features(RandomConv43(), progress=False, dtype=a.dtype)
    bytes_per = 2 if a.dtype == "f16" else 4
    stored = frames * 512 * 32 * 32 * bytes_per
    pyramid = frames * 512 * (32 * 32 + 16 * 16 + 8 * 8) * 4
    print(f"features ({a.dtype}): {stored / 2**30:.2f} GiB stored (the float32 pyramid would be "
          f"{pyramid / 2**30:.2f} GiB), {time.perf_counter() - t:.0f} s; "
          f"peak {peak_gib():.2f} GiB")
    t = time.perf_counter()
    model = vservo.train_dynamics(data, iterations=a.iterations, progress=False)
    dt = time.perf_counter() - t
    print(f"training: {a.iterations} Adam iterations in {dt:.1f} s "
          f"({dt / a.iterations:.2f} s/iteration, setup included); {model}")
    print(f"peak resident memory: {peak_gib():.2f} GiB")


if __name__ == "__main__":
    main()
