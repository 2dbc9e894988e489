"""Deep features (the torch extra): real ImageNet weights, the documented layers and shapes,
VGG16's weights-file errors."""

import numpy as np
import pytest
from conftest import require

torch = require("torch")
import torch.nn.functional as F  # noqa: E402
from skimage import data as skdata  # noqa: E402

from vservo import features as vf  # noqa: E402
from vservo.features import efficientnet as eff  # noqa: E402
from vservo.features.state import load_state_dict  # noqa: E402
from vservo.features import vgg  # noqa: E402

pytestmark = pytest.mark.torch

EGYPTIAN_CAT = 285  # ImageNet class of scikit-image's "chelsea"
ESPRESSO = 967  # ... of "coffee"


def _imagenet_input(img: np.ndarray, size: int) -> torch.Tensor:
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return (x - 127.0) / 128.0


@pytest.fixture(scope="module")
def net():
    return eff.load_pretrained(eff.EfficientNetLite0Net()).eval()


def test_efficientnet_lite0_loads_every_key_and_classifies_real_photos(net):
    state = load_state_dict(eff.weights_path())
    own = net.state_dict()
    assert set(state) == set(own) and len(own) == 296
    with torch.inference_mode():
        cat = net(_imagenet_input(skdata.chelsea(), 224)).softmax(1)[0]
        coffee = net(_imagenet_input(skdata.coffee(), 224)).softmax(1)[0]
    assert int(cat.argmax()) == EGYPTIAN_CAT and float(cat.max()) > 0.5
    assert int(coffee.argmax()) == ESPRESSO


@pytest.mark.parametrize("output_stride", [4, 8])
def test_dilated_variants_keep_the_top1_label(net, output_stride):
    dil = eff.load_pretrained(eff.EfficientNetLite0Net(output_stride=output_stride)).eval()
    x = _imagenet_input(skdata.chelsea(), 128)
    with torch.inference_mode():
        assert int(net(x).argmax()) == int(dil(x).argmax()) == EGYPTIAN_CAT


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["dilate", "upsample"])
def test_every_efficientnet_layer_has_the_documented_shape(mode):
    images = np.random.default_rng(0).integers(0, 256, (2, 128, 128, 3), dtype=np.uint8)
    for layer in vf.EFFICIENTNET_LAYERS:
        ex = vf.EfficientNetLite0(layer, mode=mode)
        y = ex(images)
        assert y.shape == (2, eff.CHANNELS[layer], 32, 32), layer
        assert y.dtype == np.float32 and np.isfinite(y).all()
        assert ex.kind == f"efficientnet-lite0:{layer}" + ("" if mode == "dilate" else "@upsample")
        assert ex.channels == eff.CHANNELS[layer]
    assert [eff.CHANNELS[l] for l in vf.EFFICIENTNET_LAYERS] == [16, 24, 40, 80, 112, 192, 320]


def test_layers_before_the_first_dilation_are_the_plain_network():
    images = np.random.default_rng(1).integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    a = vf.EfficientNetLite0("block2", mode="dilate")(images)
    b = vf.EfficientNetLite0("block2", mode="upsample")(images)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_vgg16_dilated_random_weights_have_the_documented_shapes():
    images = np.random.default_rng(2).integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    for layer in vf.VGG16_LAYERS:
        ex = vf.VGG16Dilated(layer, pretrained=False)
        y = ex(images)
        assert y.shape == (1, vgg.CHANNELS[layer], 32, 32), layer
        assert (y >= 0).all(), "outputs are taken after ReLU"
    # Dilation keeps conv3..conv5 at 32x32 without pooling: the plain layout would be 8x8.
    feats = vgg.dilated_features("conv5_3")
    x = torch.zeros(1, 3, 128, 128)
    assert feats(x).shape[-2:] == (32, 32)


def test_vgg16_without_weights_file_says_which_file_and_how_to_get_it(tmp_path):
    missing = tmp_path / "vgg16-397923af.pth"
    with pytest.raises(FileNotFoundError) as e:
        vf.VGG16Dilated("conv4_3", weights=str(missing))
    msg = str(e.value)
    assert str(missing) in msg and vgg.WEIGHTS_URL in msg and "--weights" in msg


def test_vgg16_loads_a_torchvision_state_dict(tmp_path):
    import torchvision

    torch.manual_seed(3)
    full = torchvision.models.vgg16(weights=None)
    p = tmp_path / "vgg16.pth"
    torch.save(full.state_dict(), p)
    ex = vf.VGG16Dilated("conv2_2", weights=str(p))
    assert torch.equal(ex.net.body[7].weight, full.features[7].weight)
    assert ex.fingerprint != "random-seed0"


class _NotATensor:
    pass


def test_weight_files_load_tensors_only_and_bad_ones_name_the_file(tmp_path):
    from vservo import _core
    from vservo.features import state as st

    # The packaged EfficientNet-Lite0 file (torch's legacy format) is the one known by hash.
    assert _core.file_sha256(eff.weights_path()) in st.KNOWN_LEGACY_FILES
    assert len(st.load_state_dict(eff.weights_path())) == 296
    good = tmp_path / "good.pt"
    torch.save({"w": torch.arange(3.0)}, good)
    assert torch.equal(st.load_state_dict(str(good))["w"], torch.arange(3.0))
    # Pickled code never runs: a file with an arbitrary object is refused, in either format.
    for name, zipfile in (("code.pt", True), ("code-legacy.pt", False)):
        bad = tmp_path / name
        torch.save({"w": _NotATensor()}, bad, _use_new_zipfile_serialization=zipfile)
        with pytest.raises(ValueError, match=name):
            st.load_state_dict(str(bad))
    notdict = tmp_path / "list.pt"
    torch.save([torch.ones(1)], notdict)
    with pytest.raises(ValueError, match="not a state dict"):
        st.load_state_dict(str(notdict))
    with pytest.raises(FileNotFoundError, match="absent.pt"):
        st.load_state_dict(str(tmp_path / "absent.pt"))


def test_extractors_check_their_input():
    ex = vf.EfficientNetLite0("block1")
    with pytest.raises(TypeError):
        ex(np.zeros((1, 128, 128, 3), np.float32))
    with pytest.raises(ValueError):
        ex(np.zeros((1, 100, 100, 3), np.uint8))
    with pytest.raises(ValueError, match="offered"):
        vf.open_extractor("efficientnet-lite0:block9")
    with pytest.raises(ValueError, match="unknown feature extractor"):
        vf.open_extractor("resnet50:layer1")
