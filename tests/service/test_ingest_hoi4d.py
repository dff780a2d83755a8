"""An HOI4D-layout RGB-D fixture (ZY*/H*/C*/N*/S*/s*/T*/align_rgb + align_depth 16-bit mm, camera_params/
<camera>/intrin.npy), rendered by egomono4d.synthetic, through `shards make --dataset hoi4d` and a
`depth.source: provided` job: its 3D tracks match the renderer's ground truth, and each clip's annotation
reaches the `clips` table (read with pyarrow.parquet and DuckDB, not the project's reader), FlowLabelDataset
samples and the General Flow export's instruction."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from egomono4d.io import FlowLabelDataset
from jobs.spec import load_spec
from service.cli.main import main
from service.runtime import run_job
from tests.service.conftest import render
from tests.service.test_pipeline import provided_spec

pytestmark = [pytest.mark.ray, pytest.mark.slow]

SEQUENCES = {"ZY20210800001/H1/C5/N19/S100/s02/T1": 3, "ZY20210800002/H2/C2/N07/S56/s01/T2": 4}  # Bottle, Mug


def _write_hoi4d(root):
    truth = {}
    for sequence, seed in SEQUENCES.items():
        syn = render(seed=seed)
        rgb, depth = root / sequence / "align_rgb", root / sequence / "align_depth"
        rgb.mkdir(parents=True)
        depth.mkdir(parents=True)
        for t in range(syn.frames.shape[0]):
            cv2.imwrite(str(rgb / f"{t:05d}.jpg"), syn.frames[t][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
            cv2.imwrite(str(depth / f"{t:05d}.png"), np.round(syn.depth[t] * 1000).astype(np.uint16))
        camera = sequence.split("/")[0]
        (root / "camera_params" / camera).mkdir(parents=True)
        np.save(root / "camera_params" / camera / "intrin.npy", syn.intrinsics.astype(np.float64))
        truth[sequence] = syn
    return truth


def test_hoi4d_rgbd_through_provided_depth(ray_cluster, tmp_path, capsys):
    import duckdb
    import pyarrow.parquet as pq

    root = tmp_path / "HOI4D_release"
    truth = _write_hoi4d(root)
    shards = tmp_path / "shards"
    assert main(["shards", "make", str(root), "--dataset", "hoi4d", "-o", str(shards), "--keep-native", "--no-ray",
                 "--frame-format", "png"]) == 0  # fmt: skip
    assert "hoi4d: 2 clips, 16 frames from 2 videos" in capsys.readouterr().out
    out_dir = tmp_path / "out"
    summary = run_job(load_spec(provided_spec(f"{shards}/clips-000000.tar", str(out_dir))))
    assert summary.clips_ok == 2

    clips = pq.read_table(out_dir / "clips").to_pylist()  # pyarrow directly, not open_output
    by_video = {row["video_id"]: row for row in clips}
    assert set(by_video) == set(SEQUENCES)
    bottle = by_video["ZY20210800001/H1/C5/N19/S100/s02/T1"]
    assert (bottle["dataset"], bottle["noun"], bottle["participant_id"]) == ("hoi4d", "Bottle", "H1")
    assert (bottle["segment_start_frame"], bottle["segment_stop_frame"], bottle["annotation_split"]) == (0, 7, "T1")
    assert by_video["ZY20210800002/H2/C2/N07/S56/s01/T2"]["noun"] == "Mug"

    # every Bottle reconstruction's tracks, DuckDB over clips joined with tracks3d (docs/datasets.md)
    con = duckdb.connect()
    rows = con.execute(
        f"SELECT c.clip_key, count(*) FROM read_parquet('{out_dir}/clips/*.parquet') c "
        f"JOIN read_parquet('{out_dir}/tracks3d/*.parquet') t USING (clip_key) WHERE c.noun = 'Bottle' GROUP BY 1"
    ).fetchall()
    assert [r[0] for r in rows] == [bottle["clip_key"]] and rows[0][1] > 10

    # the 3D tracks against the renderer's ground truth, in the first camera's frame (as test_pipeline)
    from egomono4d.io import open_output

    out = open_output(str(out_dir))
    for row in clips:
        syn, r = truth[row["video_id"]], out.clip(row["clip_key"])
        assert r.info["noun"] == row["noun"]
        w2c0 = np.linalg.inv(syn.extrinsics[0])
        gt_cam0 = syn.tracks_3d @ w2c0[:3, :3].T + w2c0[:3, 3]
        both = r.tracks.visible & syn.tracks_visible
        err = np.linalg.norm(r.tracks.xyz_camera0 - gt_cam0, axis=-1)[both]
        assert both.mean() > 0.5 and np.median(err) < 0.01 * syn.scene_extent, np.median(err)
        np.testing.assert_allclose(r.depths, syn.depth, atol=2e-3)  # millimetre PNGs, float16 storage

    samples = list(FlowLabelDataset(str(out_dir), as_tensors=False))
    assert sorted(s["annotation"]["noun"] for s in samples) == ["Bottle", "Mug"]

    gf = tmp_path / "gf"
    assert main(["export", str(out_dir), "--format", "general-flow", "--out", str(gf), "--frames",
                 str(shards / "clips-000000.tar"), "--queries", "visible", "--split", "train",
                 "--horizon-seconds", "0.4", "--no-progress"]) == 0  # fmt: skip
    entries = json.loads((gf / "metadata.json").read_text())["train"]
    assert sorted(e["object"] for e in entries) == ["Bottle", "Mug"]
    assert {e["video_id"] for e in entries} == set(SEQUENCES) and all(e["colors"] == "frames" for e in entries)
