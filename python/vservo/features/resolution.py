"""The resolution knob of the deep extractors: the ``@mode`` of a feature spec.

A spec is ``<network>:<layer>[@<mode>]`` (``efficientnet-lite0:block7@native``). The mode says
at which resolution the network computes the layer and at which size its maps reach the
pyramid (the Rust side, ``vs_features::Resolution``, parses the same spelling):

* ``dilate`` (default, not written in the kind): strides after output stride 4 become
  dilations, so every layer from stride 4 on stays at 32x32 for a 128x128 image (SPEC 2);
* ``os8``: dilation from output stride 8 on: deeper layers at 16x16;
* ``native``: the plain network at its own strides (EfficientNet-Lite0: block3 16x16,
  block4-5 8x8, block6-7 4x4; VGG16: conv4_3 16x16, conv5_3 8x8);
* ``os8-32``, ``native-32``: those maps resized (bilinear, ``F.interpolate`` with
  ``align_corners=False``) to 32x32, the pixel pyramid's base;
* ``upsample`` (EfficientNet-Lite0 only): the plain network on the image upsampled so the
  layer lands at 32x32.

Maps larger than 32x32 (block1, conv1_2, conv2_2) are block-meaned to 32x32 in every mode.
Without ``-32`` the pyramid starts at the layer's own size (a 4x4 base gives levels 4, 2, 1):
the dynamics and the servo then work on 1/4 (os8) to 1/64 (native block7) of the positions.
"""

from __future__ import annotations

from typing import Optional, Tuple

#: Every mode, in the order the docs list them.
MODES = ("dilate", "os8", "native", "os8-32", "native-32", "upsample")
#: The pyramid base of every map larger than it, and the size ``-32`` resizes to.
BASE = 32


def parse(mode: str, network: str) -> Tuple[str, bool]:
    """``(net_mode, resize)`` of ``mode`` (``""`` is ``dilate``): ``net_mode`` is ``dilate``,
    ``os8``, ``native`` or ``upsample``; ``resize`` whether the maps are resized to 32x32.
    ``network`` names the extractor for the error message and rules out ``upsample`` for
    VGG16."""
    m = mode or "dilate"
    offered = [x for x in MODES if x != "upsample" or network == "efficientnet-lite0"]
    if m not in offered:
        raise ValueError(
            f"unknown {network} resolution mode {mode!r}; offered: {', '.join(offered)}"
        )
    net, _, size = m.partition("-")
    return net, size == str(BASE)


def kind_suffix(mode: str) -> str:
    """What a mode adds to the feature kind: nothing for ``dilate``, ``@<mode>`` otherwise."""
    return "" if mode in ("", "dilate") else f"@{mode}"


def map_size(layer_stride: int, output_stride: Optional[int], resize: bool,
             image: int = 128) -> int:
    """Side of the maps that reach the pyramid for an ``image`` x ``image`` frame: the layer
    runs at stride ``min(layer_stride, output_stride)`` (``None``: its own stride), maps
    above 32 are block-meaned to 32, and ``resize`` brings smaller ones up to 32."""
    stride = layer_stride if output_stride is None else min(layer_stride, output_stride)
    side = image // stride
    if side > BASE or resize:
        return BASE
    return side
