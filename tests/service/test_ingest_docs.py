"""docs/datasets.md: its DuckDB query ("every `open` of a `drawer`") runs against an output whose clips
carry annotations and selects exactly those tracks (its command lines are parsed by tests/docs); the same
output's FlowLabelDataset samples batch with their annotation."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from egomono4d.commit import ShardOutputWriter
from egomono4d.io import ClipResult, Tracks3D, clip_row
from egomono4d.io.annotation import Annotation

DOC = Path(__file__).parents[2] / "docs" / "datasets.md"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def _write_output(root: Path) -> None:
    writer = ShardOutputWriter(str(root), "clips-000000", spec_hash="test", depth_units="metric")
    segments = [("P01_01_0", "open", "drawer", ("drawer",), 3), ("P01_01_1", "open", "cupboard", ("cupboard",), 2),
                ("P01_01_2", "close", "drawer", ("drawer",), 4), ("P02_01_5", "open", "cupboard", ("cupboard", "drawer"), 1)]  # fmt: skip
    for i, (own, verb, noun, nouns, n) in enumerate(segments):
        video = own.rsplit("_", 1)[0]
        key = f"{video}-{100 * i:09d}-{own}"
        T = 3
        tracks = Tracks3D.from_dense(np.zeros((n, 2)), np.zeros(n, np.int64), np.full((T, n, 3), float(i)),
                          np.full((T, n, 3), float(i)), np.ones((T, n), bool), np.ones(n))  # fmt: skip
        result = ClipResult(key=key, depths=np.ones((T, 4, 4), np.float32), confidence=np.ones((T, 4, 4), np.float32),
                            intrinsics=np.tile(np.eye(3), (T, 1, 1)), extrinsics=np.tile(np.eye(4), (T, 1, 1)),
                            flying=np.zeros((T, 4, 4), bool), tracks=tracks)  # fmt: skip
        a = Annotation("epic-kitchens-100", own, video, 100 * i + 1, 100 * i + 30, verb=verb, noun=noun,
                       all_nouns=nouns, narration=f"{verb} {noun} – ½ café", frame_base=1)  # fmt: skip
        writer.add_clip(result, clip_row(key, "clips-000000", "ok", num_frames=T, annotation=a))
    writer.commit()


def test_the_drawer_query_selects_every_open_of_a_drawer(tmp_path):
    import duckdb

    _write_output(tmp_path / "out")
    (sql,) = _blocks("sql")
    rows = duckdb.connect().execute(sql.replace("OUT", str(tmp_path / "out"))).fetchall()
    # P01_01_0 (open drawer, 3 tracks) and P02_01_5 (open cupboard, drawer among all_nouns, 1 track)
    assert [(r[0], r[5]) for r in rows] == [("P01_01-000000000-P01_01_0", i) for i in range(3)] + [
        ("P02_01-000000300-P02_01_5", 0)]  # fmt: skip
    assert rows[0][2] == "open drawer – ½ café" and rows[0][3:5] == (1, 30)  # non-ASCII, unchanged


def test_label_dataset_samples_collate_with_their_annotation(tmp_path):
    from torch.utils.data import DataLoader, default_collate

    from egomono4d.io import FlowLabelDataset

    _write_output(tmp_path / "out")
    # the clips' track counts differ, so only the annotation is batched here (by torch's default collate)
    loader = DataLoader(FlowLabelDataset(str(tmp_path / "out")), batch_size=4,
                        collate_fn=lambda samples: default_collate([s["annotation"] for s in samples]))  # fmt: skip
    (batch,) = list(loader)
    assert batch["verb"] == ["open", "open", "close", "open"]
    assert batch["all_nouns"] == ["drawer", "cupboard", "drawer", "cupboard,drawer"]
    assert batch["segment_start_frame"].tolist() == [1, 101, 201, 301] and batch["pnr_frame"].tolist() == [-1] * 4
