"""vservo.export: the whole feature function as ONNX (dynamic batch, both input layouts) and
its JSON sidecar; ONNX Runtime agrees with torch within the stated tolerance."""

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import require

onnx = require("onnx")
ort = require("onnxruntime")
require("torch")

from vservo import export as ve  # noqa: E402
from vservo.features import open_extractor  # noqa: E402

pytestmark = pytest.mark.torch

SPEC = "efficientnet-lite0:block1"  # the smallest layer: a quick export


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    out = {}
    for layout in ve.LAYOUTS:
        p = d / f"f-{layout}.onnx"
        meta = ve.export(SPEC, str(p), layout=layout, threads=2)
        out[layout] = (p, meta)
    return out


def _frames(n, seed):
    return np.random.default_rng(seed).integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)


@pytest.mark.slow
@pytest.mark.parametrize("layout", ve.LAYOUTS)
def test_export_matches_torch_at_any_batch(exported, layout):
    path, meta = exported[layout]
    ex = open_extractor(SPEC, threads=2)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    assert inp.name == "images" and not isinstance(inp.shape[0], int), "dynamic batch"
    for n in (1, 3, 7):
        x = _frames(n, n)
        feed = x if layout == "nhwc-uint8" else x.transpose(0, 3, 1, 2).astype(np.float32)
        got = sess.run(None, {"images": np.ascontiguousarray(feed)})[0]
        want = ex(x)
        assert got.shape == want.shape == (n, 16, 32, 32)
        rel = np.abs(got - want).max() / max(1.0, np.abs(want).max())
        assert rel <= ve.TOLERANCE, rel
    # The export's own check is recorded, within the tolerance.
    assert meta["check"]["rel"] <= meta["check"]["tolerance"] == ve.TOLERANCE


@pytest.mark.parametrize("layout", ve.LAYOUTS)
def test_sidecar_describes_the_graph(exported, layout):
    path, meta = exported[layout]
    side = json.loads(open(ve.sidecar_path(str(path))).read())
    assert side == json.loads(json.dumps(meta))
    assert side["format"] == ve.FORMAT
    assert side["kind"] == SPEC == open_extractor(SPEC).kind
    assert side["fingerprint"] == open_extractor(SPEC).fingerprint
    assert side["channels"] == 16 and side["map_size"] == [32, 32]
    assert side["input"]["layout"] == layout
    want_in = ["N", 128, 128, 3] if layout == "nhwc-uint8" else ["N", 3, 128, 128]
    assert side["input"]["shape"] == want_in
    assert side["input"]["dtype"] == ("uint8" if layout == "nhwc-uint8" else "float32")
    assert side["output"]["shape"] == ["N", 16, 32, 32]
    data = open(path, "rb").read()
    assert side["onnx"]["bytes"] == len(data)
    assert side["onnx"]["sha256"] == hashlib.sha256(data).hexdigest()
    assert set(side["versions"]) >= {"torch", "onnx", "onnxruntime", "vservo"}
    # The declared graph shapes agree with the sidecar.
    g = onnx.load(str(path)).graph
    dims = [d.dim_value or d.dim_param for d in g.input[0].type.tensor_type.shape.dim]
    assert dims[1:] == want_in[1:] and isinstance(dims[0], str)
    dims = [d.dim_value or d.dim_param for d in g.output[0].type.tensor_type.shape.dim]
    assert dims[1:] == [16, 32, 32]


@pytest.mark.slow
def test_cli_writes_both_files_and_reports_bad_input(tmp_path):
    out = tmp_path / "m.onnx"
    r = subprocess.run([sys.executable, "-m", "vservo.export", SPEC, "--out", str(out),
                        "--no-check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and (tmp_path / "m.json").is_file()
    assert "16 channels" in r.stdout
    r = subprocess.run([sys.executable, "-m", "vservo.export", "efficientnet-lite0:block9",
                        "--out", str(tmp_path / "x.onnx")], capture_output=True, text=True)
    assert r.returncode == 1 and "block7" in r.stderr
    with pytest.raises(ValueError, match="layout"):
        ve.export(SPEC, str(tmp_path / "y.onnx"), layout="nhwc-float16")


def test_check_fails_on_a_graph_that_differs_from_torch(exported, tmp_path):
    path, _ = exported["nhwc-uint8"]
    other = open_extractor("efficientnet-lite0:block1", pretrained=False)  # random weights
    with pytest.raises(ValueError, match="differs from torch"):
        ve.check_onnx(str(path), other, "nhwc-uint8")
