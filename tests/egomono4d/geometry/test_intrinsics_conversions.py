"""The one pixel<->normalized intrinsics conversion (`egomono4d.geometry.normalize_intrinsics` /
`denormalize_intrinsics`) takes numpy arrays and torch tensors alike: hand-derived values, the same kind and
dtype out, numpy and torch bitwise equal, the round trip exact for power-of-two sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.geometry import denormalize_intrinsics, normalize_intrinsics

K = np.array([[120.0, 0.0, 63.5], [0.0, 90.0, 47.25], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_numpy_and_torch_give_the_hand_derived_matrix(dtype):
    want = np.array([[120 / 128, 0, 63.5 / 128], [0, 90 / 96, 47.25 / 96], [0, 0, 1]], dtype)
    got_np = normalize_intrinsics(K.astype(dtype), 96, 128)
    got_t = normalize_intrinsics(torch.from_numpy(K.astype(dtype)), 96, 128)
    assert isinstance(got_np, np.ndarray) and got_np.dtype == dtype
    assert isinstance(got_t, torch.Tensor) and got_t.numpy().dtype == dtype
    np.testing.assert_array_equal(got_np, want)  # x / W correctly rounded in the input's precision
    np.testing.assert_array_equal(got_t.numpy(), got_np)


def test_batched_round_trip_and_the_input_is_not_modified():
    Ks = np.stack([K, 2 * K * [[1], [1], [0.5]]])  # (2, 3, 3)
    before = Ks.copy()
    back = denormalize_intrinsics(normalize_intrinsics(Ks, 64, 256), 64, 256)
    np.testing.assert_array_equal(back, Ks)  # power-of-two sizes: exact
    np.testing.assert_array_equal(Ks, before)
    Kt = torch.from_numpy(Ks)
    np.testing.assert_array_equal(denormalize_intrinsics(normalize_intrinsics(Kt, 64, 256), 64, 256).numpy(), Ks)


def test_integer_input_becomes_float_and_a_bad_shape_is_refused():
    assert normalize_intrinsics(np.eye(3, dtype=np.int64), 10, 10).dtype == np.float64
    assert normalize_intrinsics(torch.eye(3, dtype=torch.int64), 10, 10).dtype == torch.get_default_dtype()
    with pytest.raises(ValueError, match=r"K_pixels must have shape \(\.\.\., 3, 3\)"):
        normalize_intrinsics(np.eye(4), 10, 10)
