"""Photometric randomisation and resampling: what the training data and the service do to pixels."""

import numpy as np
import torch

from viik.vision.photometric import PHOTOMETRIC, Photometric, degrade, resample
from viik.vision.rig import look_at


def test_degrade_keeps_the_picture_and_is_seeded():
    image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a, b = degrade(image, np.random.default_rng(1)), degrade(image, np.random.default_rng(1))
    assert a.shape == image.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    none = Photometric(noise_std=(0.0, 0.0), blur_probability=0.0, jpeg_probability=0.0)
    assert np.array_equal(degrade(image, np.random.default_rng(2), none), image)


def test_resampling_moves_no_ray():
    """A bright block around the pixel a point projects to, resampled from 640x480 to 128x128,
    is centred where the scaled intrinsics project that point (to a fraction of a pixel)."""
    view = look_at("v", (1.7, 0, 1), (0.3, 0, 0.3), width=640, height=480)
    point = np.array([[0.45, 0.12, 0.4]])
    u, v = np.rint(view.project(point)[0][0]).astype(int)          # a pixel corner near the point
    image = np.zeros((480, 640, 3), np.uint8)
    image[v - 10:v + 10, u - 10:u + 10] = 255                      # centred on that corner
    small = resample(image, 128, 128).astype(float)[..., 0]
    ys, xs = np.mgrid[0:128, 0:128] + 0.5
    centre = np.array([(small * xs).sum(), (small * ys).sum()]) / small.sum()
    corner = view.resampled(128, 128).project(point)[0][0] + (np.array([u, v]) - view.project(point)[0][0]) * \
        [128 / 640, 128 / 480]
    np.testing.assert_allclose(centre, corner, atol=0.05)


def test_colour_jitter_spans_the_stated_gains():
    from viik.training.train_field import colour_jitter

    images = torch.full((64, 2, 3, 4, 4), 100, dtype=torch.uint8)
    out = colour_jitter(images, torch.Generator().manual_seed(0))
    # with gamma 1 and no offset the gain would be out / in; the spread covers the stated range
    ratio = out.mean(dim=(-1, -2)) / 100
    assert ratio.min() < 0.9 and ratio.max() > 1.1 and PHOTOMETRIC.gain == (0.8, 1.25)
    assert (out >= 0).all() and (out <= 255).all()
    per_channel = ratio.std(dim=-1)
    assert per_channel.mean() > 0.03      # the channels get different gains: a white-balance change
