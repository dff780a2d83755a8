"""make_windows / predict_windows / reconstruct_clip / ProvidedDepthPredictor on small hand-made inputs."""

import numpy as np
import pytest
import torch

from egomono4d.geometry import make_transform
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import (
    ProvidedDepthConfig,
    ProvidedDepthPredictor,
    WindowPredictor,
    make_windows,
    model_videos,
    predict_windows,
    reconstruct_clip,
)
from tests.tolerances import F64_ATOL, F64_SHORT

H, W, FX = 10, 12, 10.0
K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], dtype=np.float64)


def _sliding_plane_clip(num_frames: int, dx: float = 0.1, depth: float = 2.0):
    """Camera translating by dx along x per frame in front of the plane z = depth (camera frame).

    Backward flow (t+1 → t) is +FX·dx/depth pixels in x everywhere; T_{t,t+1} = translate(dx, 0, 0).
    """
    g = np.random.default_rng(0)
    frames = g.integers(0, 256, size=(num_frames, H, W, 3), dtype=np.uint8)
    depths = np.full((num_frames, H, W), depth, dtype=np.float64)
    backward = np.zeros((num_frames - 1, H, W, 2), dtype=np.float32)
    backward[..., 0] = FX * dx / depth
    forward = -backward
    return frames, depths, forward, backward


def test_make_windows_layout_and_extras():
    frames, depths, forward, backward = _sliding_plane_clip(8)
    weights = np.random.default_rng(1).random((7, H, W))
    batch = make_windows(frames, forward, backward, extras={"depths": depths, "backward_weights": weights})
    assert batch.windows == [(0, 4), (3, 7), (4, 8)] and len(batch) == 3
    assert batch.videos.shape == (3, 4, 3, H, W) and batch.videos.dtype == torch.uint8  # bytes until the forward
    assert torch.equal(batch.videos[1, 0].permute(1, 2, 0), torch.from_numpy(frames[3]))
    model_in = model_videos(batch.videos[1:2])
    assert model_in.dtype == torch.float32 and model_in.is_contiguous() and model_in.shape == (1, 4, 3, H, W)
    assert torch.allclose(model_in[0, 0].permute(1, 2, 0), torch.from_numpy(frames[3]).float() / 255)
    floats = make_windows(frames.astype(np.float32) / 255, forward, backward)
    assert floats.videos.dtype == torch.float32 and torch.allclose(model_videos(floats.videos), model_videos(batch.videos))
    assert batch.flows_backward.shape == (3, 3, H, W, 2)
    assert torch.allclose(batch.flows_backward[0, 0, 0, 0], torch.tensor([FX * 0.1 / 2 / W, 0.0]))  # normalized
    assert torch.equal(batch.extras["depths"][2], torch.from_numpy(depths[4:8]))  # per frame
    assert torch.equal(batch.extras["backward_weights"][1], torch.from_numpy(weights[3:6]))  # per pair
    sub = batch.select(slice(1, 3))
    assert sub.windows == [(3, 7), (4, 8)] and sub.extras["depths"].shape[0] == 2


def test_window_batches_of_several_clips_concatenate():
    from egomono4d.reconstruction import WindowBatch

    frames, depths, forward, backward = _sliding_plane_clip(7)
    a = make_windows(frames, forward, backward, extras={"depths": depths})
    b = make_windows(frames[:5], forward[:4], backward[:4], extras={"depths": depths[:5]})
    both = WindowBatch.concatenate([a, b])
    assert len(both) == len(a) + len(b) and both.windows == a.windows + b.windows
    assert torch.equal(both.extras["depths"][len(a):], b.extras["depths"])
    with pytest.raises(ValueError, match="extras"):
        WindowBatch.concatenate([a, make_windows(frames, forward, backward)])
    with pytest.raises(ValueError, match="equal window sizes"):
        WindowBatch.concatenate([a, make_windows(frames[:3], forward[:2], backward[:2], extras={"depths": depths[:3]})])


def test_make_windows_rejects_bad_input():
    frames, _depths, forward, backward = _sliding_plane_clip(6)
    with pytest.raises(ValueError, match="flows_forward must have shape"):
        make_windows(frames, forward[:-1], backward)
    bad = backward.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="flows_backward contains non-finite"):
        make_windows(frames, forward, bad)
    with pytest.raises(ValueError, match=r"extras\['x'\] must have first dimension"):
        make_windows(frames, forward, backward, extras={"x": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="frames must have shape"):
        make_windows(frames[..., :2], forward, backward)
    with pytest.raises(ValueError, match=r"finite RGB in \[0, 1\]"):
        make_windows(frames.astype(np.float32), forward, backward)
    with pytest.raises(TypeError, match="uint8"):
        make_windows(frames.astype(np.int32), forward, backward)
    with pytest.raises(ValueError, match="outside the clip"):
        make_windows(frames, forward, backward, windows=[(0, 4), (3, 7)])
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        make_windows("frames", forward, backward)


class _CountingPredictor:
    """Returns a deterministic per-window output; records the batch sizes it was called with."""

    def __init__(self):
        self.calls: list[int] = []

    def forward_window(self, videos, flows_forward, flows_backward, **extras):
        assert videos.dtype == torch.float32 and videos.is_contiguous() and float(videos.max()) <= 1.0
        self.calls.append(videos.shape[0])
        b, f, _, h, w = videos.shape
        depth = 1.0 + videos.mean(dim=2)  # (B, F, H, W), differs per window
        return WindowOutput(
            depths=depth,
            surfaces=torch.cat([torch.zeros(b, f, h, w, 2), depth[..., None]], dim=-1),
            intrinsics=torch.eye(3).expand(b, f, 3, 3),
            extrinsics=torch.eye(4).expand(b, f, 4, 4),
            weights=torch.ones(b, f - 1, h, w),
        )


def test_predict_windows_batches_and_matches_one_at_a_time():
    frames, _, forward, backward = _sliding_plane_clip(11)
    batch = make_windows(frames, forward, backward)
    assert isinstance(_CountingPredictor(), WindowPredictor)
    many = _CountingPredictor()
    out = predict_windows(many, batch, windows_per_batch=2)
    assert many.calls == [2, 2] and out.depths.shape[0] == 4
    single = _CountingPredictor()
    out1 = predict_windows(single, batch, windows_per_batch=1)
    assert single.calls == [1, 1, 1, 1]
    assert torch.equal(out.depths, out1.depths)
    with pytest.raises(ValueError, match="windows_per_batch"):
        predict_windows(many, batch, windows_per_batch=0)
    with pytest.raises(TypeError, match="no forward_window"):
        predict_windows(object(), batch)


def test_predict_windows_compact_part_by_part_equals_compacting_the_whole():
    """compact=True (the replica's form) gives exactly `predict_windows(...).compact()`, and no earlier part's
    full-precision output is still alive when the next part is predicted (weak references to its weights)."""
    import weakref

    frames, _, forward, backward = _sliding_plane_clip(11)
    batch = make_windows(frames, forward, backward)

    class Watching(_CountingPredictor):
        def __init__(self):
            super().__init__()
            self.outputs: list = []
            self.alive_at_call: list[int] = []

        def forward_window(self, videos, flows_forward, flows_backward, **extras):
            self.alive_at_call.append(sum(ref() is not None for ref in self.outputs))
            out = super().forward_window(videos, flows_forward, flows_backward, **extras)
            self.outputs.append(weakref.ref(out.weights))
            return out

    whole, parts = Watching(), Watching()
    want = predict_windows(whole, batch, windows_per_batch=1).compact()
    got = predict_windows(parts, batch, windows_per_batch=1, compact=True)
    assert whole.alive_at_call == [0, 1, 2, 3]  # the full outputs pile up until the concatenation
    assert parts.alive_at_call == [0, 0, 0, 0]
    assert got.surfaces_derived and got.weights.dtype == torch.float16
    for name in ("depths", "intrinsics", "extrinsics", "weights", "surfaces"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name


def test_predict_windows_rejects_bad_predictor_output():
    frames, _, forward, backward = _sliding_plane_clip(5)
    batch = make_windows(frames, forward, backward)

    class Wrong:
        def forward_window(self, videos, flows_forward, flows_backward):
            return {"depths": videos}

    class Short(_CountingPredictor):
        def forward_window(self, videos, flows_forward, flows_backward, **extras):
            return super().forward_window(videos[:1], flows_forward[:1], flows_backward[:1])

    with pytest.raises(TypeError, match="not WindowOutput"):
        predict_windows(Wrong(), batch)
    with pytest.raises(ValueError, match="returned 1 windows for a batch of 2"):
        predict_windows(Short(), batch)


def _provided_window(num_frames=3, **kwargs):
    frames, depths, forward, backward = _sliding_plane_clip(num_frames, **kwargs)
    return frames, depths, forward, backward, ProvidedDepthPredictor.clip_extras(depths, K)


def test_provided_depth_recovers_translation_and_masks_out_of_image():
    frames, _depths, forward, backward, extras = _provided_window(3)
    batch = make_windows(frames, forward, backward, window=3, extras=extras)
    out = predict_windows(ProvidedDepthPredictor(), batch)
    expected = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(out.extrinsics[0, 1], expected, atol=F64_ATOL)
    assert torch.allclose(out.extrinsics[0, 2], expected @ expected, atol=F64_ATOL)
    assert out.weights.shape == (1, 2, H, W)
    # flow of +0.5 px: the last column's samples land at x = 12.0 (still the image edge) → kept;
    # a bigger motion pushes columns out of the image
    frames2, _depths2, forward2, backward2, extras2 = _provided_window(2, dx=0.6)  # +3 px
    out2 = predict_windows(ProvidedDepthPredictor(), make_windows(frames2, forward2, backward2, window=2, extras=extras2))
    assert (out2.weights[0, 0, :, -2:] == 0).all() and (out2.weights[0, 0, :, :-3] == 1).all()
    assert torch.allclose(out2.extrinsics[0, 1, 0, 3], torch.tensor(0.6, dtype=torch.float64), atol=F64_ATOL)
    assert torch.allclose(out.intrinsics[0, 0], torch.tensor([[FX / W, 0, 0.5], [0, FX / H, 0.5], [0, 0, 1]], dtype=torch.float64))


def test_provided_depth_zero_weight_for_bad_depth_and_given_weights():
    frames, depths, forward, backward, _ = _provided_window(2)
    depths = depths.copy()
    depths[1, 2, 3] = np.nan  # frame t+1 pixel
    depths[1, 4, 4] = -1.0  # behind the camera
    depths[0, 7, 7] = np.inf  # frame t: samples around it are rejected
    given = np.ones((1, H, W))
    given[0, 0, 0] = 0.0
    extras = ProvidedDepthPredictor.clip_extras(depths, K, given)
    out = predict_windows(ProvidedDepthPredictor(), make_windows(frames, forward, backward, window=2, extras=extras))
    w = out.weights[0, 0]
    assert w[2, 3] == 0 and w[4, 4] == 0 and w[0, 0] == 0
    assert w[7, 6] == 0 and w[7, 7] == 0  # sample at x+0.5 px touches the inf pixel (7, 7)
    assert w[1, 1] == 1
    assert torch.isfinite(out.extrinsics).all()
    assert torch.allclose(out.extrinsics[0, 1, 0, 3], torch.tensor(0.1, dtype=torch.float64), atol=F64_ATOL)


def test_provided_depth_subsampled_points_and_single_frame():
    frames, depths, forward, backward, extras = _provided_window(2)
    predictor = ProvidedDepthPredictor(ProvidedDepthConfig(num_points=30))
    out = predict_windows(predictor, make_windows(frames, forward, backward, window=2, extras=extras))
    assert torch.allclose(out.extrinsics[0, 1, 0, 3], torch.tensor(0.1, dtype=torch.float64), atol=F64_ATOL)
    one = ProvidedDepthPredictor().forward_window(
        torch.zeros(1, 1, 3, H, W), torch.zeros(1, 0, H, W, 2), torch.zeros(1, 0, H, W, 2),
        depths=torch.from_numpy(depths[:1])[None], intrinsics_pixels=torch.from_numpy(K).expand(1, 1, 3, 3),
    )
    assert one.weights.shape == (1, 0, H, W) and torch.equal(one.extrinsics[0, 0], torch.eye(4, dtype=torch.float64))


def test_provided_depth_bad_extras_raise():
    _, depths, *_ = _sliding_plane_clip(3)
    with pytest.raises(ValueError, match="intrinsics_pixels must have shape"):
        ProvidedDepthPredictor.clip_extras(depths, np.eye(4))
    with pytest.raises(ValueError, match="depth must have shape"):
        ProvidedDepthPredictor.clip_extras(depths[0], K)
    with pytest.raises(ValueError, match="backward_weights must have shape"):
        ProvidedDepthPredictor.clip_extras(depths, K, np.ones((3, H, W)))


@pytest.mark.parametrize("num_frames", [1, 3, 4, 5, 8])
def test_reconstruct_clip_degenerate_and_short_clips(num_frames):
    frames, depths, forward, backward = _sliding_plane_clip(num_frames)
    extras = ProvidedDepthPredictor.clip_extras(depths, K)
    flows = None if num_frames == 1 else (forward, backward)
    rec = reconstruct_clip(frames, ProvidedDepthPredictor(), flows=flows, extras=extras)
    assert rec.num_frames == num_frames and rec.depths.shape == (num_frames, H, W)
    expected_windows = 1 if num_frames <= 4 else len(range(0, num_frames - 4, 3)) + 1
    assert len(rec.windows) == expected_windows
    positions = rec.extrinsics[:, :3, 3]
    assert torch.allclose(positions[:, 0], 0.1 * torch.arange(num_frames, dtype=torch.float64), atol=1e-8)
    assert torch.allclose(rec.depths, torch.from_numpy(depths), atol=1e-8)
    assert not any(rec.drift_flags)
    if num_frames == 1:
        assert torch.equal(rec.extrinsics[0], torch.eye(4, dtype=torch.float64)) and (rec.confidence == 1).all()


def test_reconstruct_clip_flow_sources():
    frames, depths, forward, backward = _sliding_plane_clip(5)
    extras = ProvidedDepthPredictor.clip_extras(depths, K)

    class Flow:
        def __init__(self):
            self.forward, self.backward = forward, backward

    class Provider:
        def compute(self, frames_in):
            assert frames_in.shape == frames.shape
            return Flow()

    a = reconstruct_clip(frames, ProvidedDepthPredictor(), flows=Flow(), extras=extras)
    b = reconstruct_clip(frames, ProvidedDepthPredictor(), flow_provider=Provider(), extras=extras)
    assert torch.allclose(a.extrinsics, b.extrinsics)
    with pytest.raises(ValueError, match="needs flows"):
        reconstruct_clip(frames, ProvidedDepthPredictor(), extras=extras)
    with pytest.raises(ValueError, match="either flows or flow_provider"):
        reconstruct_clip(frames, ProvidedDepthPredictor(), flows=Flow(), flow_provider=Provider(), extras=extras)
    with pytest.raises(TypeError, match="FlowResult or a"):
        reconstruct_clip(frames, ProvidedDepthPredictor(), flows=42, extras=extras)


@pytest.mark.slow
def test_reconstruct_clip_with_tiny_network_batched_equals_one_at_a_time():
    """The real window network (random `tiny` weights): several windows per forward = one at a time."""
    from egomono4d.model import build_model

    torch.manual_seed(0)
    model = build_model("tiny").eval()
    g = np.random.default_rng(2)
    frames = g.integers(0, 256, size=(5, 28, 42, 3), dtype=np.uint8)
    flows = (np.zeros((4, 28, 42, 2), np.float32), np.zeros((4, 28, 42, 2), np.float32))
    batched = reconstruct_clip(frames, model, flows=flows, windows_per_batch=8)
    single = reconstruct_clip(frames, model, flows=flows, windows_per_batch=1)
    assert [(w.start, w.stop) for w in batched.windows] == [(0, 4), (1, 5)]
    for name in ("depths", "extrinsics", "world_points", "confidence", "intrinsics_pixels"):
        a, b = getattr(batched, name), getattr(single, name)
        assert torch.isfinite(a).all(), name
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4), name
    assert torch.equal(batched.flying, single.flying)


def test_reconstruct_clip_batched_equals_one_at_a_time_provided_depth():
    frames, depths, forward, backward = _sliding_plane_clip(11)
    depths = depths * (1 + 0.05 * np.sin(np.arange(W))[None, None, :])  # not a plane: a real fit
    extras = ProvidedDepthPredictor.clip_extras(depths, K)
    runs = [
        reconstruct_clip(frames, ProvidedDepthPredictor(), flows=(forward, backward), extras=extras, windows_per_batch=n)
        for n in (1, 3, 8)
    ]
    for other in runs[1:]:
        for name in ("depths", "extrinsics", "world_points", "confidence", "flying"):
            assert torch.allclose(getattr(runs[0], name).double(), getattr(other, name).double(), atol=F64_ATOL), name
        assert [w.scale for w in other.windows] == pytest.approx([w.scale for w in runs[0].windows], abs=F64_SHORT)
