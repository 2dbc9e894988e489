"""Export a feature extractor as ONNX, for the native feature runtime of the Rust side.

    python -m vservo.export efficientnet-lite0:block3 --out block3.onnx
    python -m vservo.export vgg16:conv4_3 --weights vgg16-397923af.pth --out conv4_3.onnx

writes ``FILE.onnx``, the whole feature function of :class:`vservo.features.FeatureNet`
(input normalization, the network up to the layer at the spec's resolution mode, the block
mean to 32x32 where larger or the resize to 32x32 of the ``-32`` modes) with a
dynamic batch dimension, and ``FILE.json`` beside it, which the Rust loader
(``vs_features::OnnxFeatures``) reads first and checks the ONNX file against:

* ``kind``: the feature kind models record (``"efficientnet-lite0:block3"``), the same as the
  torch extractor's, so a model trained on torch features runs with the ONNX runtime;
* ``channels``, ``map_size`` (32 x 32, or the layer's own size: ``@native``, ``@os8``),
  ``input`` (name, layout, dtype, shape), ``output``;
* ``fingerprint``: the torch extractor's (a digest of its weights file);
* ``onnx``: file name, size in bytes, SHA-256 and opset (a truncated or replaced ONNX file is
  caught before parsing);
* ``versions``: torch, onnx, onnxruntime, vservo, python;
* ``check``: the export's own comparison of ONNX Runtime against torch.

Input layouts (``--layout``):

* ``nhwc-uint8`` (default): uint8 RGB ``(N, 128, 128, 3)``, the frames as a camera or the
  simulator gives them;
* ``nchw-float``: float32 ``(N, 3, 128, 128)`` holding the same 0..255 values, for runtimes
  or pipelines that feed planar floats.

Check (unless ``--no-check``): ONNX Runtime and torch on the same frames (random images and a
smooth gradient) must agree to ``max |onnx - torch| <= 1e-4 * max(1, max |torch|)``; the
export fails otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from typing import Any, Dict, Optional

import numpy as np

from . import _core

#: Layouts the exported graph can take as input.
LAYOUTS = ("nhwc-uint8", "nchw-float")
#: Relative tolerance of the export check (max-abs error over the output's max-abs scale).
TOLERANCE = 1e-4
#: Format tag of the JSON sidecar.
FORMAT = "vservo-onnx-features/1"
IMAGE_SIZE = 128

__all__ = ["export", "sidecar_path", "check_onnx", "LAYOUTS", "TOLERANCE", "FORMAT", "main"]


def sidecar_path(onnx_path: str) -> str:
    """``FILE.json`` for ``FILE.onnx`` (the extension replaced, or appended if none)."""
    root, ext = os.path.splitext(onnx_path)
    return (root if ext else onnx_path) + ".json"


def _check_frames(n: int = 4, size: int = IMAGE_SIZE) -> np.ndarray:
    """Frames for the export check: seeded random images and one smooth gradient."""
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    x[-1, ..., 0] = (xx * 2) % 256
    x[-1, ..., 1] = (yy * 2) % 256
    x[-1, ..., 2] = ((xx + yy)) % 256
    return x


def _as_layout(frames: np.ndarray, layout: str) -> np.ndarray:
    if layout == "nhwc-uint8":
        return np.ascontiguousarray(frames)
    return np.ascontiguousarray(frames.transpose(0, 3, 1, 2).astype(np.float32))


def check_onnx(onnx_path: str, extractor, layout: str, frames: Optional[np.ndarray] = None,
               threads: Optional[int] = None) -> Dict[str, Any]:
    """ONNX Runtime on ``onnx_path`` against ``extractor`` (the torch callable) on ``frames``
    (uint8 NHWC; default: :func:`_check_frames`). Returns the comparison; raises
    ``ValueError`` when it is off by more than :data:`TOLERANCE`."""
    import onnxruntime as ort

    frames = _check_frames() if frames is None else frames
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(onnx_path, opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    got = sess.run(None, {name: _as_layout(frames, layout)})[0]
    want = extractor(frames)
    if got.shape != want.shape:
        raise ValueError(f"{onnx_path}: ONNX Runtime gives shape {got.shape}, torch {want.shape}")
    diff = float(np.abs(got.astype(np.float64) - want).max())
    scale = float(max(1.0, np.abs(want).max()))
    res = {"runtime": f"onnxruntime {ort.__version__}", "frames": int(frames.shape[0]),
           "max_abs_diff": diff, "scale": scale, "rel": diff / scale, "tolerance": TOLERANCE}
    if not diff <= TOLERANCE * scale:
        raise ValueError(
            f"{onnx_path}: ONNX Runtime differs from torch by {diff:.3g} (scale {scale:.3g}, "
            f"relative {diff / scale:.3g} > {TOLERANCE})"
        )
    return res


class _NchwFloat:
    """Builds the planar-float wrapper lazily (torch is imported only when exporting)."""

    @staticmethod
    def wrap(net):
        from torch import nn

        class NchwFloat(nn.Module):
            def __init__(self, inner):
                super().__init__()
                self.inner = inner

            def forward(self, images):  # noqa: D102
                # FeatureNet takes NHWC; the exporter folds the two transposes.
                return self.inner(images.permute(0, 2, 3, 1))

        return NchwFloat(net).eval()


def export(spec: str, out: str, weights: Optional[str] = None, layout: str = "nhwc-uint8",
           pretrained: bool = True, opset: Optional[int] = None, check: bool = True,
           threads: Optional[int] = None, verbose: bool = False) -> Dict[str, Any]:
    """Export the extractor of ``spec`` (``efficientnet-lite0:<layer>[@<mode>]`` or
    ``vgg16:<layer>[@<mode>]``, modes of :mod:`vservo.features.resolution`) to ``out`` (ONNX)
    and its JSON sidecar; returns the sidecar's content.

    ``weights``: a weights file (VGG16 needs one: no package ships its ImageNet weights);
    ``pretrained=False``: seeded random weights (tests); ``opset``: the ONNX opset (default:
    the exporter's); ``check``: compare ONNX Runtime with torch (needs ``onnxruntime``)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; use one of {', '.join(LAYOUTS)}")
    import onnx
    import torch

    import vservo
    from .features import open_extractor

    ex = open_extractor(spec, weights=weights, pretrained=pretrained, threads=threads)
    net = ex.net.eval()
    frames = _check_frames(2)
    example = torch.from_numpy(_as_layout(frames, layout))
    module = net if layout == "nhwc-uint8" else _NchwFloat.wrap(net)
    out = os.fspath(out)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    # Write next to the target and rename: a reader never sees a half-written model.
    fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=os.path.dirname(os.path.abspath(out)))
    os.close(fd)
    try:
        kwargs: Dict[str, Any] = dict(
            input_names=["images"], output_names=["features"], dynamo=True,
            dynamic_shapes={"images": {0: batch}},
            external_data=False, optimize=True, verbose=verbose,
        )
        if opset is not None:
            kwargs["opset_version"] = opset
        if not verbose:
            # The dynamo exporter reports its stages on stdout; keep the CLI's output readable.
            import contextlib
            import io

            with contextlib.redirect_stdout(io.StringIO()):
                torch.onnx.export(module, (example,), tmp, **kwargs)
        else:
            torch.onnx.export(module, (example,), tmp, **kwargs)
        model = onnx.load(tmp)
        onnx.checker.check_model(model)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    opsets = {o.domain or "ai.onnx": int(o.version) for o in model.opset_import}
    c = ex.channels
    fh, fw = ex.map_size
    if layout == "nhwc-uint8":
        inp = {"name": "images", "layout": layout, "dtype": "uint8",
               "shape": ["N", IMAGE_SIZE, IMAGE_SIZE, 3]}
    else:
        inp = {"name": "images", "layout": layout, "dtype": "float32",
               "shape": ["N", 3, IMAGE_SIZE, IMAGE_SIZE]}
    versions = {"torch": torch.__version__, "onnx": onnx.__version__,
                "vservo": getattr(vservo, "__version__", "?"), "python": platform.python_version()}
    try:
        import onnxruntime

        versions["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover - the onnx extra ships it
        pass
    meta: Dict[str, Any] = {
        "format": FORMAT,
        "kind": ex.kind,
        "spec": spec,
        "extractor": spec.partition(":")[0],
        "layer": getattr(ex, "layer", spec.partition(":")[2]),
        "channels": c,
        "map_size": [fh, fw],
        "input": inp,
        "output": {"name": "features", "dtype": "float32", "shape": ["N", c, fh, fw]},
        "fingerprint": ex.fingerprint,
        "weights": os.path.abspath(weights) if weights else ("random" if not pretrained
                                                            else "package"),
        "onnx": {"file": os.path.basename(out), "bytes": os.path.getsize(out),
                 "sha256": _core.file_sha256(out), "opset": opsets.get("ai.onnx")},
        "versions": versions,
    }
    if check:
        meta["check"] = check_onnx(out, ex, layout, threads=threads)
    side = sidecar_path(out)
    with open(side + ".tmp", "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    os.replace(side + ".tmp", side)
    return meta


def main(argv: Optional[list] = None) -> int:
    """The ``python -m vservo.export`` command line."""
    p = argparse.ArgumentParser(
        prog="python -m vservo.export",
        description="Export a feature extractor (normalization, network, block mean) as ONNX "
                    "with a dynamic batch, plus a JSON sidecar for the Rust feature runtime.",
    )
    p.add_argument("spec", help="efficientnet-lite0:<block1..block7>[@MODE] or "
                                "vgg16:<conv1_2..conv5_3>[@MODE]; MODE: dilate (default), "
                                "os8, native, os8-32, native-32, upsample (EfficientNet)")
    p.add_argument("--out", required=True, help="the ONNX file to write (FILE.json beside it)")
    p.add_argument("--weights", help="weights file (VGG16: torchvision's vgg16-397923af.pth)")
    p.add_argument("--layout", default="nhwc-uint8", choices=LAYOUTS,
                   help="input layout: uint8 (N,128,128,3) or float32 0..255 (N,3,128,128)")
    p.add_argument("--random-weights", action="store_true",
                   help="seeded random weights instead of ImageNet's (tests, benchmarks)")
    p.add_argument("--opset", type=int, help="ONNX opset (default: the exporter's)")
    p.add_argument("--no-check", action="store_true",
                   help="skip the ONNX Runtime vs torch comparison")
    p.add_argument("--threads", type=int, help="torch / ONNX Runtime threads for the check")
    a = p.parse_args(argv)
    try:
        meta = export(a.spec, a.out, weights=a.weights, layout=a.layout,
                      pretrained=not a.random_weights, opset=a.opset, check=not a.no_check,
                      threads=a.threads)
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"vservo.export: {e}", file=sys.stderr)
        return 1
    msg = (f"wrote {a.out} ({meta['onnx']['bytes']} bytes, opset {meta['onnx']['opset']}) and "
           f"{sidecar_path(a.out)}: {meta['kind']}, {meta['channels']} channels, "
           f"input {meta['input']['layout']}")
    if "check" in meta:
        ck = meta["check"]
        msg += (f"; ONNX Runtime vs torch max |diff| {ck['max_abs_diff']:.3g} (relative "
                f"{ck['rel']:.3g}, tolerance {ck['tolerance']})")
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
