from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence.consistency import forward_backward_valid, photometric_mask
from egomono4d.correspondence.flow import FlowConfig, GMFlowProvider, get_flow_provider
from egomono4d.correspondence.flow_result import FlowResult, flow_to_normalized, flow_to_pixels

from .conftest import translated_clip


@pytest.fixture(scope="module")
def dis():
    return get_flow_provider(FlowConfig())


def test_directions_and_units_on_a_known_translation(dis):
    frames = translated_clip((3, -2))
    result = dis.compute(frames)
    assert result.forward.shape == (2, 64, 80, 2) and result.forward.dtype == np.float32
    inner = (slice(None), slice(8, -8), slice(8, -8))
    assert np.allclose(np.median(result.forward[inner].reshape(-1, 2), axis=0), [3, -2], atol=0.1)
    assert np.allclose(np.median(result.backward[inner].reshape(-1, 2), axis=0), [-3, 2], atol=0.1)
    # pixels that leave the image (content moves right by 3: last 3 columns) are not forward-valid
    assert not result.forward_valid[:, :, -3:].any()
    assert result.forward_valid[inner].mean() > 0.95
    assert result.forward_photometric[inner].mean() > 0.9


def test_dis_accuracy_on_static_textured_scene(dis, planar_scene):
    result = dis.compute(planar_scene.frames)
    error = np.linalg.norm(result.forward - planar_scene.flow_forward, axis=-1)
    static = ~planar_scene.dynamic_mask[:-1] & planar_scene.flow_forward_valid
    assert np.median(error[static]) <= 0.25  # goal 0.5 px; measured ~0.06 px
    backward_error = np.linalg.norm(result.backward - planar_scene.flow_backward, axis=-1)
    assert np.median(backward_error[~planar_scene.dynamic_mask[1:] & planar_scene.flow_backward_valid]) <= 0.25
    # where the GT flow is occluded or leaves the image, most pixels fail the forward-backward check
    assert result.forward_valid[static].mean() > 0.95


@pytest.mark.parametrize("preset", ["ultrafast", "fast"])
def test_other_presets_run_and_are_accurate(preset, static_scene):
    result = get_flow_provider(FlowConfig(dis_preset=preset)).compute(static_scene.frames[:3])
    error = np.linalg.norm(result.forward - static_scene.flow_forward[:2], axis=-1)
    assert np.median(error[static_scene.flow_forward_valid[:2]]) <= 0.5


def test_forward_backward_check_flags_inconsistent_pixels():
    flow = np.full((20, 30, 2), 2.0, np.float32)
    reverse = np.full((20, 30, 2), -2.0, np.float32)
    reverse[5:10, 10:20] = 3.0  # wrong where flow lands for source pixels x in [8, 18), y in [3, 8)
    valid = forward_backward_valid(flow, reverse)
    assert not valid[3:8, 9:17].any()
    assert valid[12:17, 2:20].all()
    assert not valid[:, -2:].any() and not valid[-2:, :].any()  # lands outside


def test_photometric_mask_is_the_reference_formula():
    source = np.full((8, 8, 3), 100, np.uint8)
    target = source.copy()
    target[..., 1] = 151  # max |ΔRGB| = 51 / 255 = 0.2
    mask = photometric_mask(source, target, np.zeros((8, 8, 2), np.float32))
    assert np.allclose(mask, 0.8**8, atol=1e-4)
    # sampling outside the target reads zero (zero padding): delta = 100 / 255
    outside = photometric_mask(source, source, np.full((8, 8, 2), 50.0, np.float32))
    assert np.allclose(outside, (1 - 100 / 255) ** 8, atol=1e-4)


def test_photometric_masks_are_made_only_when_read_and_equal_the_reference_formula(dis):
    frames = translated_clip((2, -1), frames=4)
    result = dis.compute(frames)
    assert not result.photometric_made  # a reconstruction that never reads them never pays for them
    window = result.frames(1, 4)  # sliced while still lazy: made from the window's own frames
    # by hand, pair by pair, with the one-pair reference formula on the uint8 frames
    forward = [photometric_mask(frames[t], frames[t + 1], result.forward[t]) for t in range(3)]
    backward = [photometric_mask(frames[t + 1], frames[t], result.backward[t]) for t in range(3)]
    assert np.array_equal(result.forward_photometric, np.stack(forward))
    assert np.array_equal(result.backward_photometric, np.stack(backward))
    assert result.photometric_made and result.forward_photometric.dtype == np.float32
    assert np.array_equal(window.forward_photometric, result.forward_photometric[1:])
    assert np.array_equal(window.backward_photometric, result.backward_photometric[1:])
    with pytest.raises(ValueError, match="photometric masks or the frames"):
        FlowResult(result.forward, result.backward, result.forward_valid, result.backward_valid)
    with pytest.raises(ValueError, match="both photometric masks or neither"):
        FlowResult(result.forward, result.backward, result.forward_valid, result.backward_valid,
                   result.forward_photometric)


def test_normalized_conversions_and_model_inputs(dis):
    flow = np.array([[[[38.4, 28.8]]]], np.float32)
    assert np.allclose(flow_to_normalized(flow, 288, 384), [0.1, 0.1])
    assert torch.allclose(flow_to_pixels(torch.tensor([0.1, 0.1]), 288, 384), torch.tensor([38.4, 28.8]))
    result = dis.compute(translated_clip((2, 1), frames=4))
    fwd, bwd = result.to_model_inputs()
    assert fwd.shape == (1, 3, 64, 80, 2) and bwd.dtype == torch.float32
    assert torch.allclose(fwd[0] * torch.tensor([80.0, 64.0]), torch.from_numpy(result.forward), atol=1e-5)
    window = result.frames(1, 3)
    assert window.num_frames == 2 and np.array_equal(window.backward[0], result.backward[1])
    masks = result.masks_to_torch()
    assert masks[0].shape == (1, 3, 64, 80) and float(masks[0].max()) <= 1.0
    with pytest.raises(ValueError, match="outside the clip"):
        result.frames(2, 9)
    batch_fwd, batch_bwd = FlowResult.batch_model_inputs([result.frames(0, 2), result.frames(2, 4)])
    assert batch_fwd.shape == (2, 1, 64, 80, 2) and torch.equal(batch_bwd[1, 0], bwd[0, 2])
    with pytest.raises(ValueError, match="differ in shape"):
        FlowResult.batch_model_inputs([result.frames(0, 2), result.frames(0, 3)])


def test_batches_match_single_clips(dis):
    clips = np.stack([translated_clip((1, 0), seed=1), translated_clip((0, 2), seed=2)])
    batch = dis.compute_batch(clips)
    assert len(batch) == 2
    assert np.allclose(batch[1].forward, dis.compute(clips[1]).forward)
    assert len(dis.compute_batch(list(clips))) == 2


def test_degenerate_inputs(dis):
    frames = translated_clip((1, 1))
    with pytest.raises(ValueError, match="uint8"):
        dis.compute(frames.astype(np.float32))
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        dis.compute(frames[..., :2])
    with pytest.raises(ValueError, match="list of clips"):
        dis.compute_batch(frames)
    with pytest.raises(ValueError, match=r"clips\[1\]"):
        dis.compute_batch([frames, frames[:, :, :, :1]])  # a bad clip of a batch is named
    with pytest.raises(ValueError, match="at least 16"):
        dis.compute(frames[:, :10])  # OpenCV's DIS would segfault on it
    one = dis.compute(frames[:1])
    assert one.num_pairs == 0 and "no frame pairs" in one.notes[0]
    uniform = dis.compute(np.full((3, 32, 32, 3), 128, np.uint8))
    assert uniform.forward.shape == (2, 32, 32, 2)
    assert any("uniform" in note for note in uniform.notes)


def test_config_errors():
    with pytest.raises(ValueError, match="unknown flow provider"):
        FlowConfig(name="raft")
    with pytest.raises(ValueError, match="unknown preset"):
        FlowConfig(dis_preset="slow")
    with pytest.raises(ValueError, match="weights required"):
        get_flow_provider(FlowConfig(name="gmflow"))


def test_gmflow_provider_from_weights_file(tmp_path):
    from safetensors.torch import save_file

    from egomono4d.model import gmflow

    torch.manual_seed(0)
    model = gmflow.GMFlow()
    path = tmp_path / "gmflow.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    provider = get_flow_provider(FlowConfig(name="gmflow", weights=str(path)))
    assert isinstance(provider, GMFlowProvider)
    frames = translated_clip((1, 0), frames=2, size=(32, 48))
    result = provider.compute(frames)
    expected, _ = model.compute_clip(torch.from_numpy(frames))
    assert result.forward.shape == (1, 32, 48, 2)
    assert np.allclose(result.forward, expected.numpy(), atol=1e-4)
    assert result.forward_valid.dtype == bool


def test_uniform_frame_notes_take_the_largest_channel_spread():
    from egomono4d.correspondence.frames import uniform_frame_notes

    rng = np.random.default_rng(0)
    frames = np.full((3, 16, 16, 3), 100, np.uint8)
    frames[0, ..., 0] = rng.integers(0, 255, (16, 16))  # one textured channel: not uniform
    frames[1, ::2, :, 2] = 101  # std 0.5 in one channel: uniform below min_std=1
    notes = uniform_frame_notes(frames)
    expected = [t for t in range(3) if frames[t].reshape(-1, 3).astype(np.float64).std(axis=0).max() < 1.0]
    assert expected == [1, 2]
    assert [int(n.split()[1]) for n in notes] == expected
