"""`write_synthetic_shard` options of `egomono4d bench train`, read back through `read_shard` (the service's
reader): `split` draws each clip's scene (K differs per clip and follows the drawn fov, by hand), and
`frame_scale_aligned` removes exactly the degraded prior's per-frame scale (median ratio to the exact depth 1
on every frame, while the smooth distortion stays)."""

from __future__ import annotations

import numpy as np

from egomono4d.io import read_shard
from egomono4d.synthetic import SceneConfig, draw_scene_config
from service.train.synthetic import write_synthetic_shard


def test_split_and_frame_scale_alignment(tmp_path):
    common = {"num_frames": 3, "height": 24, "width": 32}
    write_synthetic_shard(tmp_path / "raw.tar", [20000, 20001], prefix="eval", split="heldout", **common)
    write_synthetic_shard(tmp_path / "aligned.tar", [20000, 20001], prefix="eval", split="heldout",
                          frame_scale_aligned=True, **common)
    raw, aligned = list(read_shard(str(tmp_path / "raw.tar"))), list(read_shard(str(tmp_path / "aligned.tar")))
    assert [c.key for c in raw] == [c.key for c in aligned] == ["eval-20000", "eval-20001"]
    for seed, clip in zip((20000, 20001), raw):
        cfg = draw_scene_config(SceneConfig(**common, track_grid=8), "heldout", seed)
        f = 16 / np.tan(np.deg2rad(cfg.horizontal_fov_deg) / 2)
        assert abs(clip.metadata.intrinsics[0, 0] / f - 1) < 1e-6  # float32 K of the renderer
        assert clip.metadata.extra["scene_split"] == "heldout"
    assert raw[0].metadata.intrinsics[0, 0] != raw[1].metadata.intrinsics[0, 0]
    for r, a in zip(raw, aligned):
        exact = r.ground_truth.depth
        raw_ratio = np.median((exact / r.depth).reshape(3, -1), axis=1)
        ratio = np.median((exact / a.depth).reshape(3, -1), axis=1)
        assert np.abs(np.log(raw_ratio)).max() > 0.01  # the prior's per-frame scale is there…
        np.testing.assert_allclose(ratio, 1.0, atol=1e-3)  # …and gone after alignment
        assert np.abs(np.log(exact / a.depth)).max() > 0.01  # the shape error stays
        assert a.metadata.extra["depth"] == "degraded, frame-scale aligned"
