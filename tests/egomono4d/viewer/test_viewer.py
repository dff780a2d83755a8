"""Viewer: z-buffered point rendering, plots, the PNG snapshot, and the Rerun export (missing extra + entities)."""

from __future__ import annotations

import itertools
import sys
import types

import numpy as np
import pytest

from egomono4d.viewer import (
    ViewerExtraMissing,
    VirtualCamera,
    export_rrd,
    overview_camera,
    render_points,
    snapshot,
    trajectory_plot,
    write_png,
)
from tests.egomono4d.export.sample_clip import make_clip


def test_render_points_projects_and_keeps_the_nearest():
    K = np.array([[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]])
    camera = VirtualCamera(np.eye(4), K, 12, 16)
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.2, 0.0, 1.0], [0.0, 0.0, -1.0]])
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    image = render_points(camera, points, colors, splat=1)
    assert tuple(image[6, 8]) == (0, 255, 0)  # the nearer green point hides the red one behind it
    assert tuple(image[6, 10]) == (0, 0, 255)  # x = 0.2 m at 1 m -> u = 8 + 2
    assert not (image == 9).all(-1).any()  # behind the camera: not drawn
    assert (image == 255).all(-1).sum() == 12 * 16 - 2


def test_overview_camera_sees_the_path():
    clip = make_clip()
    camera = overview_camera(clip, clip.world_point_cloud()[clip.valid_mask()], 240, 320)
    uv, z = camera.project(clip.extrinsics[:, :3, 3])
    assert (z > 0).all()
    assert ((uv >= 0) & (uv < [320, 240])).all()


def test_trajectory_plot_draws_each_path():
    t = np.linspace(0, 1, 20)
    a = np.stack([t, np.zeros_like(t), np.zeros_like(t)], -1)
    b = a + np.array([0, 0, 0.3])
    image = trajectory_plot({"predicted": a, "ground truth": b}, size=(200, 300))
    assert image.shape == (200, 300, 3) and image.dtype == np.uint8
    for color in [(230, 57, 70), (29, 161, 242)]:
        assert (image == color).all(-1).sum() > 50


def test_snapshot_png(tmp_path):
    clip = make_clip(num_frames=4, height=24, width=32)
    image = snapshot(clip, width=320)
    assert image.shape[0] == 240 and image.dtype == np.uint8
    scene = image[:, :320]
    assert (scene != 255).any(-1).mean() > 0.05  # points were rendered
    write_png(tmp_path / "s.png", image)
    import cv2

    assert cv2.imread(str(tmp_path / "s.png")).shape == image.shape


def test_rerun_missing_extra_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    with pytest.raises(ViewerExtraMissing, match=r"egomono4d\[viewer\].*--png"):
        export_rrd(make_clip(), tmp_path / "x.rrd")


def _fake_rerun(monkeypatch, logged: list):
    """A stand-in `rerun` module recording (entity, archetype name, kwargs, args) of every log call."""

    class Archetype:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class Stream:
        def __init__(self, **kwargs):
            self.saved = None

        def save(self, path):
            self.saved = path
            open(path, "wb").close()

        def set_time(self, timeline, **kwargs):
            logged.append(("time", timeline, kwargs, ()))

        def log(self, entity, archetype, static=False):
            logged.append((entity, type(archetype).__name__, getattr(archetype, "kwargs", {}),
                           getattr(archetype, "args", ())))

        def flush(self):
            pass

    fake = types.ModuleType("rerun")
    fake.RecordingStream = Stream
    fake.ViewCoordinates = types.SimpleNamespace(RIGHT_HAND_Y_DOWN=Archetype())
    for name in ("Points3D", "Transform3D", "Pinhole", "Image", "DepthImage", "LineStrips3D"):
        setattr(fake, name, type(name, (Archetype,), {}))
    monkeypatch.setitem(sys.modules, "rerun", fake)


def test_rerun_export_logs_the_entities(tmp_path, monkeypatch):
    """With a stand-in `rerun` module: the recording is saved and holds points, camera, image, depth, tracks."""
    logged: list = []
    _fake_rerun(monkeypatch, logged)
    clip = make_clip(num_frames=3)
    path = export_rrd(clip, tmp_path / "clip.rrd")
    assert path.exists()
    entities = {(e, kind) for e, kind, *_ in logged}
    for expected in [("world/points", "Points3D"), ("world/camera", "Transform3D"), ("world/camera", "Pinhole"),
                     ("world/camera/image", "Image"), ("world/camera/depth", "DepthImage"),
                     ("world/tracks/f000001", "LineStrips3D"), ("world/camera_path/f000002", "LineStrips3D")]:  # fmt: skip
        assert expected in entities
    frames = [kw["sequence"] for e, timeline, kw, *_ in logged if e == "time" and timeline == "frame"]
    assert frames == [0, 1, 2]
    transforms = [kw for e, kind, kw, *_ in logged if kind == "Transform3D"]
    np.testing.assert_allclose(transforms[2]["translation"], clip.extrinsics[2, :3, 3])


def test_rerun_export_logs_each_segment_once_and_shows_the_same_strips(tmp_path, monkeypatch):
    """The track and path strips grow as the visible positions (T), not as re-logged prefixes (T²): every
    segment is logged once, at its frame; the segments logged up to frame t are exactly the consecutive visible
    positions of the strips so far (the dense view, read independently)."""
    from egomono4d.io import Tracks3D

    rng = np.random.default_rng(2)
    num_frames, num_tracks = 40, 25
    clip = make_clip(num_frames=num_frames, height=12, width=16)
    xyz = rng.normal(size=(num_frames, num_tracks, 3))
    visible = rng.random((num_frames, num_tracks)) < 0.7  # gaps: a strip joins the visible positions around one
    visible[:, 0] = False  # a track never seen
    clip.tracks = Tracks3D.from_dense(np.zeros((num_tracks, 2)), 0, xyz, xyz, visible, np.ones(num_tracks))
    logged: list = []
    _fake_rerun(monkeypatch, logged)
    export_rrd(clip, tmp_path / "clip.rrd")
    frame, by_frame = 0, {"tracks": {}, "path": {}}
    for entity, kind, kw, args in logged:
        if entity == "time" and kind == "frame":
            frame = kw["sequence"]
        for name in ("tracks", "path"):
            if entity.startswith(f"world/{'camera_path' if name == 'path' else name}/"):
                assert entity.endswith(f"f{frame:06d}") and kind == "LineStrips3D"
                assert frame not in by_frame[name]  # once per frame
                by_frame[name][frame] = [np.asarray(s) for s in args[0]]
    positions = sum(len(s) for strips in by_frame["tracks"].values() for s in strips)
    seen = visible.sum(0)
    assert positions == 2 * int((seen - 1)[seen > 0].sum())  # two ends per segment, one segment per later position
    assert sum(len(s) for strips in by_frame["path"].values() for s in strips) == 2 * (num_frames - 1)
    dense_xyz, dense_visible = clip.tracks_3d, clip.tracks_visible
    for t in (1, 17, num_frames - 1):
        expected = set()
        for n in range(num_tracks):
            strip = dense_xyz[: t + 1, n][dense_visible[: t + 1, n]]
            expected |= {(tuple(a), tuple(b)) for a, b in itertools.pairwise(strip)}
        got = {(tuple(s[0]), tuple(s[1])) for f, strips in by_frame["tracks"].items() if f <= t for s in strips}
        assert got == expected, t
        path = {(tuple(s[0]), tuple(s[1])) for f, strips in by_frame["path"].items() if f <= t for s in strips}
        centres = clip.extrinsics[: t + 1, :3, 3]
        assert path == {(tuple(a), tuple(b)) for a, b in itertools.pairwise(centres)}
