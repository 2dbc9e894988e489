"""The resolution knob of the deep extractors (issue 21): every mode's map size, and the
extractors against an independent torch reference (tests/reference.py) on rendered frames."""

import numpy as np
import pytest
from conftest import require

torch = require("torch")

import reference  # noqa: E402
from vservo import features as vf  # noqa: E402
from vservo.features import efficientnet as eff  # noqa: E402
from vservo.features.state import load_state_dict  # noqa: E402
from vservo.features import resolution  # noqa: E402
from vservo.features import vgg  # noqa: E402

pytestmark = pytest.mark.torch

#: (H = W) of each EfficientNet-Lite0 block's maps per mode, for 128x128 frames.
EFF_SIZES = {
    "dilate": [32, 32, 32, 32, 32, 32, 32],
    "os8": [32, 32, 16, 16, 16, 16, 16],
    "native": [32, 32, 16, 8, 8, 4, 4],
    "os8-32": [32] * 7,
    "native-32": [32] * 7,
    "upsample": [32] * 7,
}


@pytest.fixture(scope="module")
def frames(tiny_data):
    """Rendered frames of the benchmark (first and middle of two trajectories)."""
    im = tiny_data.images
    return np.ascontiguousarray(np.stack([im[0, 0], im[0, 5], im[1, 0], im[1, 9]]))


@pytest.fixture(scope="module")
def state():
    return load_state_dict(eff.weights_path())


def test_modes_have_one_spelling_and_name_the_choices():
    assert vf.MODES == list(resolution.MODES)
    assert resolution.parse("", "vgg16") == ("dilate", False)
    assert resolution.parse("native-32", "efficientnet-lite0") == ("native", True)
    with pytest.raises(ValueError, match="os8-32"):
        resolution.parse("native-16", "efficientnet-lite0")
    with pytest.raises(ValueError, match="offered"):
        vf.open_extractor("vgg16:conv5_3@upsample", pretrained=False)
    assert vf.open_extractor("efficientnet-lite0:block7@dilate").kind == \
        "efficientnet-lite0:block7"


@pytest.mark.parametrize("mode", [m for m in resolution.MODES if m not in ("dilate", "upsample")])
def test_every_efficientnet_layer_has_its_modes_map_size(mode, frames):
    for layer, side in zip(vf.EFFICIENTNET_LAYERS, EFF_SIZES[mode]):
        ex = vf.open_extractor(f"efficientnet-lite0:{layer}@{mode}")
        assert ex.map_size == (side, side), (layer, mode)
        assert ex.kind == f"efficientnet-lite0:{layer}@{mode}"
        y = ex(frames[:2])
        assert y.shape == (2, eff.CHANNELS[layer], side, side) and np.isfinite(y).all()


@pytest.mark.slow
@pytest.mark.parametrize("mode,sizes", [("os8", [32, 16, 16]), ("native", [32, 16, 8]),
                                        ("native-32", [32, 32, 32])])
def test_vgg16_layers_have_their_modes_map_size(mode, sizes, frames):
    # conv1_2 and conv2_2 come before every pool the modes change (block-meaned to 32x32).
    for layer, side in zip(("conv3_3", "conv4_3", "conv5_3"), sizes):
        ex = vf.VGG16Dilated(layer, pretrained=False, mode=mode)
        assert ex.map_size == (side, side)
        assert ex(frames[:1]).shape == (1, vgg.CHANNELS[layer], side, side), (layer, mode)


@pytest.mark.parametrize("mode", ["native", "os8", "native-32", "os8-32"])
@pytest.mark.parametrize("layer", ["block3", "block5", "block7"])
def test_efficientnet_modes_equal_the_functional_reference(layer, mode, frames, state):
    got = vf.open_extractor(f"efficientnet-lite0:{layer}@{mode}")(frames)
    want = reference.features(f"efficientnet-lite0:{layer}@{mode}", frames, state)
    assert got.shape == want.shape
    assert reference.rel_diff(got, want) <= 1e-5


def test_vgg16_native_equals_plain_torchvision(frames):
    for layer in ("conv5_3",):
        ex = vf.VGG16Dilated(layer, pretrained=False, mode="native")
        st = ex.net.body.state_dict()
        want = reference.features(f"vgg16:{layer}@native", frames[:2], st)
        assert reference.rel_diff(ex(frames[:2]), want) <= 1e-5


def test_the_reference_is_not_trivially_equal(frames, state):
    """The reference tells the modes apart: native block7 is not the dilated block7 pooled."""
    native = reference.features("efficientnet-lite0:block7@native", frames, state)
    os8 = reference.features("efficientnet-lite0:block7@os8", frames, state)
    pooled = torch.nn.functional.avg_pool2d(torch.from_numpy(os8), 4).numpy()
    assert native.shape == pooled.shape == (4, 320, 4, 4)
    assert reference.rel_diff(pooled, native) > 1e-2


def _safetensors(path):
    """Every tensor of a safetensors file, read with numpy alone (the format: an 8-byte header
    length, a JSON header, the raw little-endian data)."""
    import json

    b = open(path, "rb").read()
    n = int.from_bytes(b[:8], "little")
    header = json.loads(b[8:8 + n])
    dtypes = {"F32": "<f4", "F16": "<f2", "U32": "<u4"}
    return {k: np.frombuffer(b[8 + n + v["data_offsets"][0]:8 + n + v["data_offsets"][1]],
                             dtype=dtypes[v["dtype"]]).reshape(v["shape"]).astype(np.float64)
            for k, v in header.items() if k != "__metadata__"}


def _numpy_action(t, raw, goal_raw, w, lam, n_levels=3, n_f=5):
    """SPEC section 4 solved from the model file's arrays: standardize, pool the pyramid,
    term maps a_t = W_t * y + B_t (untied n_f x n_f neighbourhoods, zero padding), then
    u = (J^T D J + diag lambda)^-1 J^T D z clipped to [-1, 1], D = w / (H_l W_l)."""
    mean, std = t["standardizer.mean"], t["standardizer.std"]

    def pyramid(x):
        levels = [(x.astype(np.float64) - mean[:, None, None]) / std[:, None, None]]
        for _ in range(n_levels - 1):
            p = levels[-1]
            levels.append(0.25 * (p[:, ::2, ::2] + p[:, 1::2, ::2] + p[:, ::2, 1::2]
                                  + p[:, 1::2, 1::2]))
        return levels

    ys, gs = pyramid(raw), pyramid(goal_raw)
    c = raw.shape[0]
    hess, grad, r = np.diag(np.asarray(lam, np.float64)), np.zeros(4), n_f // 2
    for l, (y, g) in enumerate(zip(ys, gs)):
        h, wd = y.shape[1:]
        wt, bt = t[f"level{l}.w"], t[f"level{l}.b"]  # (C, H, 5, nf, nf, W), (C, H, 5, W)
        yp = np.pad(y, ((0, 0), (r, r), (r, r)))
        patches = np.stack([np.stack([yp[:, dy:dy + h, dx:dx + wd] for dx in range(n_f)])
                            for dy in range(n_f)])  # (nf, nf, C, H, W)
        a = np.einsum("chtyxw,yxchw->cthw", wt, patches) + bt.transpose(0, 2, 1, 3)
        z = (g - y - a[:, 0]).reshape(c, -1)
        jac = a[:, 1:].reshape(c, 4, -1)
        d = np.asarray(w[l * c:(l + 1) * c]) / (h * wd)
        hess += np.einsum("c,cip,cjp->ij", d, jac, jac)
        grad += np.einsum("c,cip,cp->i", d, jac, z)
    return np.clip(np.linalg.solve(hess, grad), -1.0, 1.0)


def test_servo_on_a_4x4_pyramid_equals_a_numpy_solve_on_a_rendered_episode(tiny_data, tmp_path):
    """block7@native (4x4 maps, levels 4/2/1): the servo's actions along a closed-loop rendered
    episode equal SPEC 4 solved in numpy from the model file."""
    import vservo
    from conftest import TINY_TASK, TINY_TRAIN

    ex = vf.open_extractor("efficientnet-lite0:block7@native")
    data = tiny_data.with_features(ex, progress=False)
    assert data.features.shape[-2:] == (4, 4)
    model = vservo.train_dynamics(data, progress=False, **TINY_TRAIN)
    assert model.levels == [(4, 4), (2, 2), (1, 1)]
    path = tmp_path / "native.safetensors"
    model.save(str(path))
    tensors = _safetensors(path)
    rng = np.random.default_rng(5)
    w = rng.uniform(0.5, 2.0, model.n_cl)
    lam = [0.2, 0.5, 1.0, 2.0]
    task = vservo.VecTask(1, TINY_TASK)
    task.reset([0], ["train"], [7])
    goal = ex(task.goals())[0]
    servo = vservo.ServoPolicy(model, vservo.Theta(list(w), lam), goal, servo="paper")
    for _ in range(6):
        feats = ex(task.observations())[0]
        u = servo.act(feats)
        want = _numpy_action(tensors, feats, goal, w, lam)
        np.testing.assert_allclose(u, want, rtol=0, atol=1e-5)
        task.step(np.asarray(u, np.float32)[None])
