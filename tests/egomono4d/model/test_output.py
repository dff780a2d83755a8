"""WindowOutput: batching helpers keep the intrinsics source."""

from __future__ import annotations

import pytest
import torch

from egomono4d.model import WindowOutput


def _output(b: int, source: str = "predicted") -> WindowOutput:
    return WindowOutput(
        torch.rand(b, 3, 4, 5),
        torch.rand(b, 3, 4, 5, 3),
        torch.eye(3).expand(b, 3, 3, 3),
        torch.eye(4).expand(b, 3, 4, 4),
        torch.rand(b, 2, 4, 5),
        intrinsics_source=source,
    )


def test_select_concatenate_and_to_keep_tensors_and_source():
    out = _output(3, "supplied")
    parts = [out.select(0), out.select(slice(1, 3))]
    back = WindowOutput.concatenate(parts)
    assert back.intrinsics_source == "supplied"
    torch.testing.assert_close(back.depths, out.depths)
    assert back.to(dtype=torch.float64).weights.dtype == torch.float64


def test_concatenate_refuses_mixed_sources_and_empty_lists():
    with pytest.raises(ValueError, match="different intrinsics sources"):
        WindowOutput.concatenate([_output(1, "predicted"), _output(1, "supplied")])
    with pytest.raises(ValueError, match="at least one"):
        WindowOutput.concatenate([])


def _camera_output(b: int = 2, f: int = 3, h: int = 6, w: int = 8) -> WindowOutput:
    K = torch.tensor([[0.9, 0.0, 0.45], [0.0, 1.2, 0.55], [0.0, 0.0, 1.0]]).expand(b, f, 3, 3)
    depths = 1.0 + torch.rand(b, f, h, w)
    return WindowOutput(depths, None, K, torch.eye(4).expand(b, f, 4, 4), torch.rand(b, f - 1, h, w))


def test_derived_surfaces_are_the_pinhole_points_of_depths_and_normalized_K():
    """Surfaces given as None are z · K⁻¹ [u, v, 1] at the pixel centres ((u + 0.5) / W): checked by hand."""
    out = _camera_output()
    h, w = out.depths.shape[-2:]
    u = (torch.arange(w) + 0.5) / w
    v = (torch.arange(h) + 0.5) / h
    z = out.depths
    expected = torch.stack([z * ((u[None, :] - 0.45) / 0.9), z * ((v[:, None] - 0.55) / 1.2), z], dim=-1)
    assert out.surfaces_derived and out.surfaces.shape == (2, 3, h, w, 3)
    torch.testing.assert_close(out.surfaces, expected, rtol=1e-6, atol=1e-6)
    assert out.surfaces is out.surfaces  # made once
    assert out.select(1).surfaces_derived and torch.equal(out.select(1).surfaces, out.surfaces[1:2])
    # made surfaces are carried by a slice or a same-dtype move (not derived again), not by a cast
    assert out.select(1)._surfaces is not None and out.to(dtype=torch.float32)._surfaces is not None
    assert out.to(dtype=torch.float64)._surfaces is None and _camera_output().select(0)._surfaces is None
    assert out.to(device="cpu", dtype=out.depths.dtype) is out  # already there: itself, as Tensor.to
    torch.testing.assert_close(out.to(dtype=torch.float64).surfaces, out.surfaces.double(), rtol=1e-6, atol=1e-6)


def test_stored_surfaces_stay_what_was_given():
    """The network's own surfaces (what the losses read) are kept as given, not recomputed."""
    out = _output(2)
    assert not out.surfaces_derived and out.surfaces is out._surfaces
    assert torch.equal(out.select(1).surfaces, out.surfaces[1:2])
    assert torch.equal(out.to(dtype=torch.float64).surfaces, out.surfaces.double())
    mixed = WindowOutput.concatenate([out, _camera_output(1, 3, 4, 5)])
    assert not mixed.surfaces_derived and mixed.surfaces.shape == (3, 3, 4, 5, 3)


def test_the_compact_form_ships_six_bytes_per_pixel_and_reads_back_the_same():
    """`compact()` (what a replica ships): depths float32 + weights float16, surfaces left out of the pickle
    even after they were read; its own storage (a window of a larger batch pickles alone); `.to(float32)` gives
    the weights back exactly as float16 rounded them, and the derived surfaces equal the stored ones."""
    import pickle

    b, f, h, w = 4, 5, 32, 40
    full = _camera_output(b, f, h, w)
    full = WindowOutput(full.depths, full.surfaces.clone(), full.intrinsics, full.extrinsics, full.weights)
    one = full.select(slice(0, 1)).compact()
    pixels = f * h * w
    assert one.weights.dtype == torch.float16 and one.surfaces_derived and one.depths.device.type == "cpu"
    assert one.depths.untyped_storage().nbytes() == 4 * pixels  # its own storage, not the 4-window batch's
    assert one.surfaces.shape == (1, f, h, w, 3)  # read: the shipped pickle still leaves them out
    shipped = len(pickle.dumps(one, protocol=5))
    assert 4 * pixels + 2 * (f - 1) * h * w <= shipped < 6 * pixels + 4096  # vs 20 B/pixel stored in full
    back = pickle.loads(pickle.dumps(one, protocol=5)).to(dtype=torch.float32)
    assert back.weights.dtype == torch.float32 and back._surfaces is None
    torch.testing.assert_close(back.weights, full.weights[:1].half().float(), rtol=0, atol=0)
    torch.testing.assert_close(back.surfaces, full.surfaces[:1], rtol=0, atol=0)
    assert torch.equal(back.depths, full.depths[:1]) and back.intrinsics_source == "predicted"
