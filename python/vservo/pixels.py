"""Pixel features in numpy (SPEC 2): RGB block means to 32x32. The same numbers as the Rust
pipeline's ``pixels`` features, as a feature callable (the reference for custom ones)."""

import numpy as np


class PixelFeatures:
    """``images`` uint8 (N, H, W, 3) -> float32 (N, 3, 32, 32) block means (raw 0..255)."""

    kind = "pixels"
    channels = 3

    def __call__(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
            raise ValueError(f"images must be uint8 (N, H, W, 3), got {images.dtype} {images.shape}")
        n, h, w, _ = images.shape
        if h % 32 or w % 32:
            raise ValueError(f"image size {w}x{h} must be a multiple of 32")
        fy, fx = h // 32, w // 32
        # Sum in exact integers, then scale in float32 as the Rust code does.
        s = images.reshape(n, 32, fy, 32, fx, 3).astype(np.uint32).sum(axis=(2, 4))
        out = s.astype(np.float32) * np.float32(1.0 / (fx * fy))
        return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


pixel_features = PixelFeatures()
