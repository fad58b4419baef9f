"""Property tests of image decoding: any bytes give an exact image or an ImageError naming the
view, never another exception."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from viik.service.images import ImageError, decode_views
from viik.vision.rig import DEFAULT_RIG

RIG = DEFAULT_RIG
MODES = ["1", "L", "LA", "P", "RGB", "RGBA", "CMYK", "I;16", "I", "F"]


def _views(front: bytes) -> dict[str, bytes]:
    ok = io.BytesIO()
    Image.new("RGB", (RIG.width, RIG.height), (10, 20, 30)).save(ok, format="PNG")
    return {name: (front if name == "front" else ok.getvalue()) for name in RIG.names}


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.binary(max_size=2048))
def test_arbitrary_bytes_are_an_image_error(data):
    try:
        decode_views(_views(data), RIG)
    except ImageError as exc:
        assert exc.field == "images.front"


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(mode=st.sampled_from(MODES), fmt=st.sampled_from(["PNG", "JPEG"]),
       size=st.sampled_from([(RIG.width, RIG.height), (64, 64), (RIG.width, RIG.height + 1)]),
       seed=st.integers(0, 2**16))
def test_real_images_decode_exactly_or_are_rejected(mode, fmt, size, seed):
    rgb = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    img = Image.fromarray(rgb).convert(mode) if mode not in ("I;16", "I", "F") else \
        Image.fromarray(rgb[..., 0].astype(np.uint16) * 257).convert(mode)
    buf = io.BytesIO()
    try:
        img.save(buf, format=fmt)
    except (OSError, ValueError, KeyError):
        return                                  # Pillow cannot write this mode in this format
    try:
        views = np.stack(decode_views(_views(buf.getvalue()), RIG))
    except ImageError as exc:
        assert exc.field == "images.front"
        return
    assert views.shape == (len(RIG.names), 3, RIG.height, RIG.width) and views.dtype == np.uint8
    assert size == (RIG.width, RIG.height)
    with Image.open(io.BytesIO(buf.getvalue())) as again:
        assert again.mode not in ("I;16", "I", "F")    # wide pixels are rejected, never clipped
        if fmt == "PNG":
            np.testing.assert_array_equal(views[0].transpose(1, 2, 0), np.asarray(again.convert("RGB")))
