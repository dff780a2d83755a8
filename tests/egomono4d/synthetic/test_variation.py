"""Per-clip scene draws (`draw_scene_config`) and the layout / loop-path controls of `SceneConfig`:
held-out draws never fall in a training range; the drawn layout is what the renderer shows (the camera
starts where asked, K follows the drawn fov, depth at the image centre changes with the room); the loop
path comes back to its start every period without repeating a frame; bad layouts are refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.synthetic import HELDOUT_RANGES, TRAIN_RANGES, SceneConfig, draw_scene_config, render_clip

BASE = SceneConfig(num_frames=3, height=24, width=32, track_grid=2, num_moving_bodies=0)


def _inside(value: float, union) -> bool:
    return any(lo <= value <= hi for lo, hi in union)


def test_heldout_draws_avoid_every_training_range():
    for seed in range(40):
        tr, ho = draw_scene_config(BASE, "train", seed), draw_scene_config(BASE, "heldout", seed)
        for cfg, ranges, other in ((tr, TRAIN_RANGES, HELDOUT_RANGES), (ho, HELDOUT_RANGES, TRAIN_RANGES)):
            values = {"room_width": cfg.room_high[0] - cfg.room_low[0], "room_height": cfg.room_high[1],
                      "room_depth": cfg.room_high[2] - cfg.room_low[2], "table_x": cfg.table_offset[0],
                      "table_z": cfg.table_offset[1], "camera_x": cfg.camera_start[0],
                      "pitch_deg": cfg.camera_pitch_deg, "fov_deg": cfg.horizontal_fov_deg, "motion": cfg.camera_motion}
            for name, v in values.items():
                assert _inside(v, getattr(ranges, name)), (name, v)
                assert not _inside(v, getattr(other, name)), (name, v)
    assert draw_scene_config(BASE, "train", 3) == draw_scene_config(BASE, "train", 3)
    assert draw_scene_config(BASE, "train", 3) != draw_scene_config(BASE, "train", 4)
    with pytest.raises(ValueError, match="split='test'"):
        draw_scene_config(BASE, "test", 0)


def test_the_drawn_layout_is_what_is_rendered():
    cfg = draw_scene_config(BASE, "heldout", 5)
    clip = render_clip(cfg, seed=5)
    # the camera starts at camera_start up to the head's bob and jitter (a few cm)
    assert np.linalg.norm(clip.extrinsics[0, :3, 3] - np.array(cfg.camera_start)) < 0.05
    f = (cfg.width / 2) / np.tan(np.deg2rad(cfg.horizontal_fov_deg) / 2)  # pinhole, by hand
    assert clip.intrinsics[0, 0] == pytest.approx(f) and clip.intrinsics[1, 1] == pytest.approx(f)
    default = render_clip(BASE, seed=5)
    assert not np.allclose(clip.depth[0], default.depth[0], atol=0.01)


def test_loop_path_revisits_its_start_every_period_without_repeating_frames():
    cfg = SceneConfig(num_frames=61, height=24, width=32, track_grid=2, num_moving_bodies=0, fps=15.0,
                      camera_path="loop", loop_radius=0.2, loop_period_s=2.0)
    clip = render_clip(cfg, seed=2)
    p = clip.extrinsics[:, :3, 3]
    # one period = 30 frames; half a period puts the head 2 r = 0.4 m away (the loop's diameter)
    assert np.linalg.norm(p[30] - p[0]) < 0.03 and np.linalg.norm(p[60] - p[30]) < 0.03
    assert np.linalg.norm(p[15] - p[0]) > 0.3
    assert np.abs(clip.frames[30].astype(float) - clip.frames[0].astype(float)).mean() > 1.0


@pytest.mark.parametrize(("field", "value", "problem"), [
    ("room_low", (-2.0, 0.5, -2.0), "floor is at y = 0"),
    ("room_high", (2.0, 1.5, 2.5), "ceiling"),
    ("table_offset", (1.8, 0.0), "from the walls"),
    ("camera_start", (0.0, 2.5, -0.65), "inside the room"),
    ("camera_path", "spiral", "'drift' or 'loop'"),
    ("loop_radius", 0.0, "(0, 0.5]"),
])
def test_bad_layouts_are_refused_by_name(field, value, problem):
    with pytest.raises(ValueError, match=rf"SceneConfig\.{field}=.*{__import__('re').escape(problem)}"):
        SceneConfig(**{field: value})
