"""EgoMono4D on the `tiny` preset: shapes for any B and F ≥ 2, batching, supplied intrinsics, input errors."""

from __future__ import annotations

import pytest
import torch

from egomono4d.model import build_model, get_config
from egomono4d.model.config import EgoMono4DConfig


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_model("tiny")


def _window(b, f, h=96, w=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    videos = torch.rand(b, f, 3, h, w, generator=g)
    flows = 0.01 * torch.randn(b, f - 1, h, w, 2, generator=g)
    return videos, flows, -flows


@pytest.fixture(scope="module")
def batch_output(tiny):
    videos, fwd, bwd = _window(2, 3)
    with torch.no_grad():
        return (videos, fwd, bwd), tiny.forward_window(videos, fwd, bwd)


def test_shapes_and_conventions(batch_output):
    _, out = batch_output
    assert out.depths.shape == (2, 3, 96, 128)
    assert out.surfaces.shape == (2, 3, 96, 128, 3)
    assert out.intrinsics.shape == (2, 3, 3, 3) and out.extrinsics.shape == (2, 3, 4, 4)
    assert out.weights.shape == (2, 2, 96, 128)
    assert ((out.weights > 0) & (out.weights < 1)).all()
    torch.testing.assert_close(out.extrinsics[:, 0], torch.eye(4).expand(2, 4, 4))
    torch.testing.assert_close(out.surfaces[..., 2], out.depths)
    torch.testing.assert_close(out.intrinsics[:, 1:], out.intrinsics[:, :1].expand(-1, 2, -1, -1))
    rot = out.extrinsics[..., :3, :3]
    torch.testing.assert_close(
        rot @ rot.transpose(-1, -2), torch.eye(3).expand(2, 3, 3, 3), atol=1e-4, rtol=0
    )
    assert out.intrinsics_source == "predicted"


def test_batched_windows_equal_one_at_a_time(tiny, batch_output):
    (videos, fwd, bwd), out = batch_output
    with torch.no_grad():
        single = tiny.forward_window(videos[1:], fwd[1:], bwd[1:])
    for name in ("depths", "intrinsics", "extrinsics", "weights"):
        torch.testing.assert_close(getattr(single, name), getattr(out, name)[1:], atol=1e-4, rtol=1e-4)


def test_two_frame_window_float64_inputs(tiny):
    with torch.no_grad():
        out = tiny.forward_window(*(x.double() for x in _window(1, 2, seed=3)))
    assert out.extrinsics.shape == (1, 2, 4, 4) and out.weights.shape == (1, 1, 96, 128)
    assert out.depths.dtype == torch.float32 and torch.isfinite(out.depths).all()


def test_supplied_intrinsics_drive_surfaces_and_are_recorded(tiny, batch_output):
    (videos, fwd, bwd), predicted = batch_output
    K = torch.tensor([[0.9, 0.0, 0.45], [0.0, 1.2, 0.55], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    K_pixels = torch.tensor([[0.9 * 128, 0.0, 0.45 * 128], [0.0, 1.2 * 96, 0.55 * 96], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    with torch.no_grad():
        out = tiny.forward_window(videos, fwd, bwd, intrinsics_pixels=K_pixels)  # pixel K in, normalized out
    assert out.intrinsics_source == "supplied"
    torch.testing.assert_close(out.intrinsics, K[:, None].expand(2, 3, 3, 3))
    torch.testing.assert_close(out.depths, predicted.depths)
    u = (10 + 0.5) / 128
    expected_x = out.depths[0, 1, 20, 10] * (u - 0.45) / 0.9
    torch.testing.assert_close(out.surfaces[0, 1, 20, 10, 0], expected_x)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda v, f, b: (v[:, :1], f[:, :0], b[:, :0]), "at least 2 frames"),
        (lambda v, f, b: (v, f[:, :, :-1], b), "flows_forward must be"),
        (lambda v, f, b: (v * 255, f, b), r"RGB in \[0, 1\]"),
        (lambda v, f, b: (v[:, :, :2], f, b), r"videos must be \(B, F, 3, H, W\)"),
        (lambda v, f, b: (v, f, b * float("nan")), "flows_backward contains NaN"),
    ],
)
def test_bad_inputs_are_named(tiny, change, message):
    with pytest.raises(ValueError, match=message):
        tiny.forward_window(*change(*_window(1, 2)))


def test_bad_supplied_intrinsics(tiny):
    with pytest.raises(ValueError, match="intrinsics"):
        tiny.forward_window(*_window(1, 2), intrinsics_pixels=torch.eye(3)[None].repeat(3, 1, 1))
    with pytest.raises(ValueError, match="positive focal"):
        tiny.forward_window(*_window(1, 2), intrinsics_pixels=torch.zeros(1, 3, 3))


def test_presets_and_config_errors():
    assert get_config("vitl14").unidepth.encoder.output_idx == [21, 22, 23, 24]
    assert get_config("vits14").adapters.embed_dim == 384
    with pytest.raises(ValueError, match="unknown model preset"):
        get_config("vitg14")
    with pytest.raises(ValueError, match=r"adapters\.embed_dim"):
        EgoMono4DConfig(unidepth=get_config("vitl14").unidepth)
