"""The one preprocessing implementation: resize modes, crop offsets, intrinsics and masks follow the image."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io.preprocess import REFERENCE_CROP_HW, Preprocessing


def test_crop_mode_scales_to_cover_then_centre_crops():
    pre = Preprocessing.to_resolution((256, 456), (288, 384), "crop")
    assert pre.resize_hw == (288, 513) and pre.crop_hw == (288, 384) and pre.crop_offsets() == (0, 64)
    frame = np.zeros((256, 456, 3), np.uint8)
    assert pre.image(frame).shape == (288, 384, 3)
    assert Preprocessing.to_resolution((288, 384), (288, 384), "crop").name == "native"


def test_stretch_and_none_modes():
    pre = Preprocessing.to_resolution((100, 300), (50, 60), "stretch")
    assert pre.resize_hw == pre.crop_hw == (50, 60)
    assert Preprocessing.to_resolution((50, 60), (50, 60), "none").name == "native"
    with pytest.raises(ValueError, match="resize='none' but the frames are 300x100"):
        Preprocessing.to_resolution((100, 300), (50, 60), "none")
    with pytest.raises(ValueError, match="resize mode 'zoom'"):
        Preprocessing.to_resolution((100, 300), (50, 60), "zoom")


def test_intrinsics_follow_resize_and_crop():
    pre = Preprocessing.to_resolution((256, 456), (288, 384), "crop")
    K = np.array([[300.0, 0, 228], [0, 300.0, 128], [0, 0, 1]])
    s = 288 / 256  # both axes: 456 * 1.125 = 513
    np.testing.assert_allclose(pre.intrinsics(K, (256, 456)), [[300 * s, 0, 228 * s - 64], [0, 300 * s, 128 * s], [0, 0, 1]])
    stacked = pre.intrinsics(np.stack([K, K]), (256, 456))
    assert stacked.shape == (2, 3, 3)


def test_masks_and_depth_use_nearest_neighbour():
    pre = Preprocessing.to_resolution((40, 80), (20, 20), "crop")  # cover (20, 40), crop left 10
    mask = np.zeros((40, 80), bool)
    mask[:, 40:] = True
    out = pre.mask(mask)
    assert out.dtype == bool and out.shape == (20, 20)
    np.testing.assert_array_equal(out, np.broadcast_to(np.arange(20) >= 10, (20, 20)))
    depth = np.where(mask, 2.0, 1.0).astype(np.float32)
    assert set(np.unique(pre.depth(depth))) == {1.0, 2.0}  # no mixed depths across the edge


def test_reference_preset_and_bad_configuration():
    assert Preprocessing().output_hw((480, 640)) == REFERENCE_CROP_HW
    with pytest.raises(ValueError, match=r"crop .* is larger than the resize"):
        Preprocessing(resize_hw=(10, 10), crop_hw=(20, 20))
    from service.ingest import Preprocessing as ReExported

    assert ReExported is Preprocessing
