"""Photometric randomisation: what separates one real camera's pixels from another's.

Two cameras of one rig differ in white balance (a gain per colour channel), tone curve
(gamma), sensor noise, focus (blur) and compression (JPEG). Training images are drawn
through a random instance of each, so that the scene field keys on geometry and texture,
not on the renderer's exact colours:

    I' = JPEG_q( blur_sigma( 255 (g_c I / 255)^gamma + n ) ),   n ~ N(0, s^2)

with ``g_c`` drawn per channel. The expensive parts (blur, JPEG) are applied when the
training data is made (:func:`degrade`); gains and gamma, per view and per step, during
training (:func:`viik.training.train_field.colour_jitter`).

Example:
    >>> image = np.full((8, 8, 3), 128, np.uint8)
    >>> degrade(image, np.random.default_rng(0)).shape
    (8, 8, 3)
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

__all__ = ["Photometric", "PHOTOMETRIC", "degrade", "resample"]


@dataclass(frozen=True)
class Photometric:
    """Ranges of the randomisation (each drawn uniformly; a probability says how often it applies)."""

    gain: tuple[float, float] = (0.8, 1.25)          # per channel
    gamma: tuple[float, float] = (0.8, 1.25)
    noise_std: tuple[float, float] = (0.0, 6.0)      # grey levels
    blur_probability: float = 0.3
    blur_sigma_px: tuple[float, float] = (0.3, 1.2)
    jpeg_probability: float = 0.5
    jpeg_quality: tuple[int, int] = (50, 95)


PHOTOMETRIC = Photometric()


def degrade(image: np.ndarray, rng: np.random.Generator, spec: Photometric = PHOTOMETRIC) -> np.ndarray:
    """Noise, blur and JPEG of one (H, W, 3) uint8 image at its native resolution."""
    from PIL import Image, ImageFilter

    out = image.astype(np.float32) + rng.normal(0, rng.uniform(*spec.noise_std), image.shape)
    pil = Image.fromarray(np.clip(out, 0, 255).astype(np.uint8))
    if rng.random() < spec.blur_probability:
        pil = pil.filter(ImageFilter.GaussianBlur(float(rng.uniform(*spec.blur_sigma_px))))
    if rng.random() < spec.jpeg_probability:
        buffer = io.BytesIO()
        pil.save(buffer, format="JPEG", quality=int(rng.integers(spec.jpeg_quality[0], spec.jpeg_quality[1] + 1)))
        pil = Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")
    return np.asarray(pil)


def resample(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) with Pillow's bilinear filter, which maps pixel
    centres as ``(x + 0.5) W / width - 0.5``: with the pixel origin at a corner, the intrinsics
    scaled by ``diag(width / W, height / H, 1)`` (:meth:`viik.vision.rig.CameraView.resampled`)
    describe the result exactly.

    >>> resample(np.zeros((480, 640, 3), np.uint8), 128, 128).shape
    (128, 128, 3)
    """
    from PIL import Image

    if image.shape[1] == width and image.shape[0] == height:
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.Resampling.BILINEAR))
