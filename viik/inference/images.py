"""Decoding and validation of the request's camera images.

Images must be PNG or JPEG, rectified, each at exactly its view's size in the rig: a view
of another size is rejected, because its calibration would not describe it (the engine
resamples every view to the field's working resolution itself, with the intrinsics scaled
to match). The pixel count is checked from the header before any pixel is decoded, so a
decompression bomb costs nothing.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io

import numpy as np
from PIL import Image, UnidentifiedImageError

from viik.vision.rig import CameraRig

__all__ = ["ImageError", "decode_base64_views", "decode_views", "cache_key", "rig_digest"]

MAX_PIXELS = 4096 * 4096
#: Pillow modes whose conversion to RGB is exact: 8 bits per channel (or 1-bit).
_EIGHT_BIT_MODES = {"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr", "La"}


class ImageError(ValueError):
    """A view could not be used; ``field`` names it (e.g. ``images.front``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def _check_names(names: list[str], rig: CameraRig, where: str) -> None:
    expected = rig.names
    missing = [n for n in expected if n not in names]
    unknown = [n for n in names if n not in expected]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing views {missing}")
        if unknown:
            parts.append(f"unknown views {unknown}")
        raise ImageError(where, f"{'; '.join(parts)}; the rig has views {expected}")


def rig_digest(rig: CameraRig) -> bytes:
    """sha256 of the rig's canonical JSON: the same images with another calibration are another image set."""
    import json

    return hashlib.sha256(json.dumps(rig.to_json(), sort_keys=True, separators=(",", ":")).encode()).digest()


def _decode_one(raw: bytes, field: str, view) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(raw)) as img:
            if img.format not in ("PNG", "JPEG"):
                raise ImageError(field, f"image format {img.format} is not supported; send PNG or JPEG")
            w, h = img.size
            if w * h > MAX_PIXELS:
                raise ImageError(field, f"image is {w}x{h} pixels, over the limit of {MAX_PIXELS} pixels")
            if (w, h) != (view.width, view.height):
                raise ImageError(field, f"image is {w}x{h}; its view in the rig is {view.width}x{view.height} "
                                        "(send the camera's rectified image at its calibrated size)")
            if img.mode not in _EIGHT_BIT_MODES:
                # 16-bit or float pixels: convert("RGB") would clip them, not scale them.
                raise ImageError(field, f"image mode {img.mode!r} is not 8 bits per channel; send 8-bit RGB "
                                        "(or greyscale, palette, RGBA, CMYK)")
            orientation = img.getexif().get(0x0112, 1)
            if orientation not in (None, 1):
                # A rotated view would not match the rig's calibration: the camera's pixels are wanted.
                raise ImageError(field, f"image has EXIF orientation {orientation}; send the camera's pixels "
                                        "unrotated (orientation 1)")
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except ImageError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise ImageError(field, f"bytes are not a readable PNG or JPEG image ({type(exc).__name__})") from None


def cache_key(payload: dict, rig: CameraRig, base64_encoded: bool) -> str:
    """sha256 of a request's views (name + bytes, in rig order), without decoding pixels.

    ``payload`` maps view names to raw bytes, or to base64 text when ``base64_encoded``.
    The view names are checked here, so a bad set fails before any hashing or decoding.
    """
    _check_names(list(payload), rig, "images")
    # The encoding is part of the key: base64 text sent as a multipart file part must not hit the
    # entry of the same text sent (and decoded) as JSON.
    digest = hashlib.sha256(b"base64\0" if base64_encoded else b"raw\0")
    digest.update(rig_digest(rig))
    for name in rig.names:
        raw = payload[name]
        digest.update(name.encode() + b"\0")
        digest.update(raw.encode("ascii", "replace") if base64_encoded else raw)
        digest.update(b"\1")
    return digest.hexdigest()


def decode_views(files: dict[str, bytes], rig: CameraRig) -> list[np.ndarray]:
    """Raw image bytes per view -> (3, H_v, W_v) uint8 arrays in rig order."""
    _check_names(list(files), rig, "images")
    return [_decode_one(files[v.name], f"images.{v.name}", v).transpose(2, 0, 1) for v in rig.views]


def decode_base64_views(images: dict[str, str], rig: CameraRig) -> np.ndarray:
    """Base64 strings per view -> as :func:`decode_views`."""
    _check_names(list(images), rig, "images")
    files = {}
    for name, text in images.items():
        try:
            files[name] = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise ImageError(f"images.{name}", "not valid base64") from None
    return decode_views(files, rig)
