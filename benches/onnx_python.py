"""The Python half of `cargo bench --bench onnx`: ONNX Runtime (Python) and torch eager on the
same exported feature model and the same frames as the Rust backends.

    python benches/onnx_python.py MODEL.onnx SPEC FRAMES.u8 --threads 2 [--layout L]

FRAMES.u8: uint8 (N, 128, 128, 3); a batch of b takes the first b frames. A small server, so
that the bench can interleave short slices of every runtime (this machine is shared: load
changes within seconds): it prints one JSON line of versions, then answers each request line
``<onnxruntime|torch> <batch> <seconds>`` with a JSON list of per-call wall times (s); an
empty line or EOF ends it.
"""

import argparse
import json
import sys
import time

import numpy as np


def times(fn, seconds, min_calls=5, max_calls=2000):
    fn()  # warm-up
    out = []
    t_end = time.perf_counter() + seconds
    while len(out) < min_calls or (time.perf_counter() < t_end and len(out) < max_calls):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("model")
    p.add_argument("spec")
    p.add_argument("frames")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--layout", default="nhwc-uint8")
    a = p.parse_args()

    import onnxruntime as ort
    import torch

    import vservo
    from vservo.features import open_extractor

    torch.set_num_threads(a.threads)
    frames = np.fromfile(a.frames, dtype=np.uint8).reshape(-1, 128, 128, 3)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    sess = ort.InferenceSession(a.model, opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    ex = open_extractor(a.spec, threads=a.threads)
    print(json.dumps({"onnxruntime": ort.__version__, "torch": torch.__version__,
                      "vservo": vservo.__version__, "torch_threads": torch.get_num_threads()}),
          flush=True)
    calls = {}
    for b in range(1, frames.shape[0] + 1):
        x = np.ascontiguousarray(frames[:b])
        xin = (np.ascontiguousarray(x.transpose(0, 3, 1, 2).astype(np.float32))
               if a.layout == "nchw-float" else x)
        xt = torch.from_numpy(x)

        def run_torch(xt=xt):
            with torch.inference_mode():
                ex.net(xt)

        calls[("onnxruntime", b)] = (lambda xin=xin: sess.run(None, {name: xin}))
        calls[("torch", b)] = run_torch
    for line in sys.stdin:
        if not line.strip():
            break
        rt, b, secs = line.split()
        print(json.dumps(times(calls[(rt, int(b))], float(secs), min_calls=3)), flush=True)


if __name__ == "__main__":
    main()
