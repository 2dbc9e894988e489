"""Feature extraction cost: ms per 128x128 image for every extractor and layer, at batch 1
and batch 32, with torch eager and with ONNX Runtime (the sidecar's default backend),
measured in one run on this CPU.

Run: .venv/bin/python benches/features.py [--layers efficientnet-lite0:block1,...] [--threads 2]
"""

import argparse
import time
import warnings

import numpy as np
import torch

from vservo.features import EFFICIENTNET_LAYERS, VGG16_LAYERS, open_extractor


def ms_per_image(ex, images: np.ndarray, reps: int) -> float:
    ex(images)  # warm-up
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        ex(images)
        best = min(best, time.perf_counter() - t)
    return 1e3 * best / len(images)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = [f"efficientnet-lite0:{l}" for l in EFFICIENTNET_LAYERS] + [
        f"vgg16:{l}" for l in VGG16_LAYERS
    ]
    p.add_argument("--layers", default=",".join(default))
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--reps", type=int, default=3)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(0)
    b1 = rng.integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    b32 = rng.integers(0, 256, (32, 128, 128, 3), dtype=np.uint8)
    print(f"feature extraction, ms per image, {a.threads} threads")
    print("| extractor | channels | torch b1 | torch b32 | ORT b1 | ORT b32 |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for spec in a.layers.split(","):
        row = []
        for backend in ("torch", "onnxruntime"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ex = open_extractor(spec, pretrained=not spec.startswith("vgg16"),
                                    threads=a.threads, backend=backend)
            row += [ms_per_image(ex, b1, a.reps * 3), ms_per_image(ex, b32, a.reps)]
        print(f"| {spec} | {ex.channels} | " + " | ".join(f"{v:.2f}" for v in row) + " |")


if __name__ == "__main__":
    main()
