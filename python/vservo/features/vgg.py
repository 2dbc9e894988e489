"""VGG16 made dilated as the SPEC says (section 2): torchvision's VGG16 layout with pool3 and
pool4 removed, conv4_x dilated by 2 and conv5_x by 4, so conv3..conv5 stay at 32x32 for a
128x128 input. Output stride 8 keeps pool3 and dilates conv5_x by 2 (conv4/conv5 at 16x16);
output stride 16 is the plain network (conv4_3 16x16, conv5_3 8x8). The module keeps
torchvision's layer indices, so torchvision's ImageNet state dict (``vgg16-397923af.pth``)
loads into it unchanged.

VGG16's ImageNet weights are never downloaded: they load from a path the user gives or from
torch's local hub cache, and a missing file is a :class:`FileNotFoundError` that names the
file and says how to get it.
"""

from __future__ import annotations

import os
from typing import Dict, Optional

import torch
from torch import nn

from .state import load_state_dict

#: torchvision's file name of the ImageNet VGG16 weights.
WEIGHTS_FILE = "vgg16-397923af.pth"
WEIGHTS_URL = "https://download.pytorch.org/models/" + WEIGHTS_FILE
#: Layer -> index of its ReLU in ``features`` (outputs are taken after ReLU).
LAYER_RELU: Dict[str, int] = {
    "conv1_2": 3,
    "conv2_2": 8,
    "conv3_3": 15,
    "conv4_3": 22,
    "conv5_3": 29,
}
LAYERS = list(LAYER_RELU)
CHANNELS = {"conv1_2": 64, "conv2_2": 128, "conv3_3": 256, "conv4_3": 512, "conv5_3": 512}
#: Spatial size of each layer's output for a 128x128 input (block-meaned to 32 where larger).
SIZE_AT_128 = {"conv1_2": 128, "conv2_2": 64, "conv3_3": 32, "conv4_3": 32, "conv5_3": 32}
#: Stride of each layer's output in the plain network.
LAYER_STRIDE = {"conv1_2": 1, "conv2_2": 2, "conv3_3": 4, "conv4_3": 8, "conv5_3": 16}
#: Output stride per network mode of :mod:`vservo.features.resolution` (16: plain VGG16, the
#: deepest offered layer's own stride).
OUTPUT_STRIDE = {"dilate": 4, "os8": 8, "native": 16}
POOL3, POOL4 = 16, 23
CONV4 = (17, 19, 21)
CONV5 = (24, 26, 28)


def default_weights_path() -> str:
    """Where torch's hub cache keeps torchvision's VGG16 weights on this machine."""
    return os.path.join(torch.hub.get_dir(), "checkpoints", WEIGHTS_FILE)


def dilated_features(layer: str, output_stride: int = 4) -> nn.Sequential:
    """``vgg16().features`` up to ``layer``'s ReLU (random initialisation), its pools after
    ``output_stride`` (4, 8 or 16) removed and the convolutions after them dilated."""
    import torchvision

    if layer not in LAYER_RELU:
        raise ValueError(f"unknown VGG16 layer {layer!r}; offered: {', '.join(LAYERS)}")
    if output_stride not in (4, 8, 16):
        raise ValueError(f"VGG16 output_stride must be 4, 8 or 16, got {output_stride}")
    feats = torchvision.models.vgg16(weights=None).features
    dilations = []
    if output_stride <= 4:
        feats[POOL3] = nn.Identity()
        dilations += [(i, 2) for i in CONV4]
    if output_stride <= 8:
        feats[POOL4] = nn.Identity()
        dilations += [(i, 16 // output_stride) for i in CONV5]
    for i, d in dilations:
        conv = feats[i]
        assert isinstance(conv, nn.Conv2d)
        conv.dilation = (d, d)
        conv.padding = (d, d)
    return feats[: LAYER_RELU[layer] + 1]


def load_weights(feats: nn.Sequential, path: Optional[str]) -> str:
    """Load ImageNet weights (torchvision's state dict, ``features.*`` keys) into ``feats``.
    Returns the path used. Raises FileNotFoundError naming the file when it is absent."""
    p = path or default_weights_path()
    if not os.path.isfile(p):
        raise FileNotFoundError(
            f"VGG16 ImageNet weights not found at {p}. Nothing is downloaded at run time: "
            f"fetch {WEIGHTS_URL} on a machine with internet access and pass its path "
            f"(weights=... in Python, --weights FILE to fqi), or copy it to "
            f"{default_weights_path()}"
        )
    state = load_state_dict(p)
    sub = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    if not sub:
        raise ValueError(f"{p}: no `features.*` tensors: not a torchvision VGG16 state dict")
    own = feats.state_dict()
    missing = [k for k in own if k not in sub]
    if missing:
        raise ValueError(f"{p}: missing VGG16 tensors {missing[:4]}...")
    feats.load_state_dict({k: sub[k] for k in own}, strict=True)
    return p
