"""The torch feature sidecar of the ``fqi`` binary (``crates/vs-features``, ``TorchSidecar``).

Started as ``python -m vservo.features.serve --spec efficientnet-lite0:block3 [--weights F]
[--threads N]``, it loads the extractor once, then answers feature requests on stdin/stdout:

* handshake: one JSON line on stdout, ``{"ok": true, "kind", "channels", "height", "width",
  "fingerprint", "versions"}`` or ``{"ok": false, "error": "..."}`` (then it exits 1);
* request: ``b"VSRQ"`` + little-endian u32 ``n, h, w`` + ``n*h*w*3`` RGB bytes (``n = 0``
  ends the session);
* response: ``b"VSRS"`` + u32 status; status 0: u32 ``n, c, fh, fw`` + float32 LE features
  (N, C, fh, fw); status 1: u32 length + a UTF-8 error message (the session goes on).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from typing import BinaryIO, Optional

REQ, RESP = b"VSRQ", b"VSRS"


def _read_exact(f: BinaryIO, n: int) -> Optional[bytes]:
    buf = bytearray()
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf.extend(chunk)
    return bytes(buf)


def _hello(out: BinaryIO, msg: dict) -> None:
    out.write((json.dumps(msg) + "\n").encode())
    out.flush()


def serve(spec: str, weights: Optional[str], threads: Optional[int], inp: BinaryIO,
          out: BinaryIO, backend: str = "auto") -> int:
    """Run the protocol on binary streams; returns the process exit code."""
    try:
        import numpy as np
        import torch

        from . import open_extractor

        ex = open_extractor(spec, weights=weights, threads=threads, backend=backend)
    except ImportError as e:
        _hello(out, {"ok": False, "error": (
            f"{e}. The deep features need torch and vservo's torch extra in the Python that "
            f"runs the sidecar: pip install 'vservo[torch]' (or `bash scripts/setup-python.sh` "
            f"in the repository), or point VSERVO_PYTHON at a Python that has them")})
        return 1
    except (FileNotFoundError, ValueError) as e:
        _hello(out, {"ok": False, "error": str(e)})
        return 1
    import vservo

    _hello(out, {
        "ok": True, "kind": ex.kind, "channels": ex.channels,
        "height": ex.map_size[0], "width": ex.map_size[1],
        "fingerprint": ex.fingerprint,
        "versions": {"torch": torch.__version__, "vservo": getattr(vservo, "__version__", "?"),
                     "threads": torch.get_num_threads(), "backend": ex.backend},
    })
    while True:
        head = _read_exact(inp, 16)
        if head is None:
            return 0
        if head[:4] != REQ:
            sys.stderr.write(f"vservo sidecar: bad request magic {head[:4]!r}\n")
            return 2
        n, h, w = struct.unpack("<III", head[4:])
        if n == 0:
            return 0
        body = _read_exact(inp, n * h * w * 3)
        if body is None:
            return 2
        try:
            images = np.frombuffer(body, dtype=np.uint8).reshape(n, h, w, 3)
            feats = np.ascontiguousarray(ex(images), dtype="<f4")
            nn_, c, fh, fw = feats.shape
            out.write(RESP + struct.pack("<IIIII", 0, nn_, c, fh, fw))
            out.write(feats.tobytes())
        except Exception as e:  # reported to the Rust side; the session goes on
            msg = f"{type(e).__name__}: {e}".encode()
            out.write(RESP + struct.pack("<II", 1, len(msg)) + msg)
        out.flush()


def main(argv: Optional[list] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", required=True)
    p.add_argument("--weights", default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--backend", default="auto", choices=["auto", "torch", "onnxruntime"],
                   help="inference engine (auto: onnxruntime when installed, else torch)")
    a = p.parse_args(argv)
    # Nothing but protocol bytes may reach stdout: keep the real one, point prints at stderr.
    out = sys.stdout.buffer
    sys.stdout = sys.stderr
    return serve(a.spec, a.weights, a.threads, sys.stdin.buffer, out, a.backend)


if __name__ == "__main__":
    sys.exit(main())
