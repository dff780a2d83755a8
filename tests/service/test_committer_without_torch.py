"""A committer needs no torch: the commit path (the committer's module, the reconstruct kind it loads to open its
writer, the sink, the Parquet writer, a finished clip unpickled from the finish task) imports neither torch nor
the flow code, the model or the reconstruct stages (OpenCV's image codecs, 0.3 s, stay: the io package reads images). Every job starts a few committers, each a fresh Ray worker process; torch alone was ~1.7 s of a
committer's 2.1 s of imports (and its memory), so this is part of every job's start-up.

Checked in a fresh interpreter that stores one clip through exactly those calls; the stored frames are then read
back with pyarrow directly (not the project's reader) and compared with the clip that was pickled."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from egomono4d.io import clip_row
from tests.egomono4d.export.sample_clip import make_clip

CHILD = textwrap.dedent(
    """
    import json, pickle, sys
    import service.runtime.committer  # the actor's module, as a Ray worker imports it
    from egomono4d.commit import open_sink
    from service.runtime.kinds import kind_named

    out, finished, kind_name, options = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
    kind = kind_named(kind_name)  # what ShardCommitter.begin does
    with open(finished, "rb") as f:
        result, row = pickle.load(f)  # a finish task's (result, row), as ray.get hands it over
    sink = open_sink(out, spec_hash="h", spec={}, heartbeat=False)
    writer = kind.open_writer(sink, "clips-000000", input_url="/in/clips-000000.tar", fingerprint="f", **options)
    assert writer.add_clip(result, row) is None
    frames = kind.num_frames(result)
    writer.commit()
    sink.close()
    print(json.dumps({"frames": frames, "heavy": sorted(m for m in sys.modules
                      if m.split(".")[0] == "torch" or m.startswith("egomono4d.correspondence.flow")
                      or m.startswith("egomono4d.model") or m == "egomono4d.geometry"
                      or m in ("service.reconstruct.stages", "service.runtime.providers"))}))
    """
)


def store_in_a_fresh_interpreter(tmp_path: Path, kind: str, finished: tuple, **options) -> tuple[Path, dict]:
    """(output folder, the child's report) after storing `finished` through the committer's calls of `kind`."""
    path = tmp_path / "finished.pkl"
    path.write_bytes(pickle.dumps(finished))
    out = tmp_path / "out"
    repo = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", CHILD, str(out), str(path), kind, json.dumps(options)],
                          capture_output=True, text=True, cwd=repo, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return out, json.loads(done.stdout.strip().splitlines()[-1])


def test_a_committer_stores_a_clip_without_importing_torch(tmp_path):
    clip = make_clip(num_frames=4)
    row = clip_row(clip.key, "clips-000000", "ok", num_frames=4, depth_units="metric")
    out, report = store_in_a_fresh_interpreter(tmp_path, "reconstruct", (clip, row), depth_units="metric",
                                               include_points=False)  # fmt: skip
    assert report == {"frames": 4, "heavy": []}
    (frames_file,) = (out / "frames").glob("*.parquet")
    table = pq.read_table(frames_file).to_pydict()
    assert table["clip_key"] == [clip.key] * 4
    assert table["frame_index"] == [0, 1, 2, 3]
    stored = np.stack([np.frombuffer(b, "<f2") for b in table["depth"]])  # docs/formats.md: float16 bytes, row-major
    np.testing.assert_array_equal(stored.reshape(clip.depths.shape), clip.depths.astype(np.float16))


def test_a_pseudolabel_committer_stores_labels_without_importing_torch(tmp_path):
    """The same for `kind: pseudolabel` (its kind imports the spec, the flow provider and the priors' torch only
    where they run); the label tar is read back with tarfile + numpy, not the project's label reader."""
    import io
    import tarfile

    from egomono4d.pseudolabel import PseudoLabels

    rng = np.random.default_rng(0)
    labels = PseudoLabels(
        prior_depth=rng.uniform(0.5, 3.0, (3, 6, 8)).astype(np.float16),
        prior_intrinsics=np.broadcast_to(np.array([[1.0, 0, 0.5], [0, 1.3, 0.5], [0, 0, 1]], np.float32), (3, 3, 3)).copy(),
        non_flying=rng.uniform(size=(3, 6, 8)) > 0.2, static=rng.uniform(size=(3, 6, 8)) > 0.3,
        info={"height": 6, "width": 8},
    )  # fmt: skip
    out, report = store_in_a_fresh_interpreter(tmp_path, "pseudolabel", (labels, {"key": "clip-a", "status": "ok",
                                                                                  "error": None}))  # fmt: skip
    assert report == {"frames": 3, "heavy": []}
    with tarfile.open(out / "labels/clips-000000.tar") as tar:
        depth = np.load(io.BytesIO(tar.extractfile("clip-a.prior_depth.npy").read()))
        static = np.load(io.BytesIO(tar.extractfile("clip-a.static.npy").read()))
    np.testing.assert_array_equal(depth, labels.prior_depth)
    np.testing.assert_array_equal(static, labels.static)
    assert (out / "manifests/clips-000000.json").is_file()
