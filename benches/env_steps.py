"""Steps/s of the gymnasium environments: the single env against the Rust vector env at
N = 1, 8, 32 (random actions; autoreset included), measured in one run.

Run: .venv/bin/python benches/env_steps.py [--steps 600]
"""

import argparse
import time

import numpy as np

import vservo


def single(steps: int) -> float:
    env = vservo.CarFollowEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def vector(n: int, steps: int) -> float:
    env = vservo.CarFollowVecEnv(n)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    calls = max(1, steps // n)
    t = time.perf_counter()
    for _ in range(calls):
        env.step(rng.uniform(-0.3, 0.3, (n, 4)).astype(np.float32))
    return calls * n / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600)
    a = p.parse_args()
    base = single(a.steps)
    print("| env | steps/s | vs single env |")
    print("| --- | ---: | ---: |")
    print(f"| CarFollowEnv | {base:.0f} | 1.00 |")
    for n in (1, 8, 32):
        r = vector(n, a.steps * max(1, n // 4))
        print(f"| CarFollowVecEnv, N = {n} | {r:.0f} | {r / base:.2f} |")


if __name__ == "__main__":
    main()
