"""Rerun `.rrd` export of one clip (needs the optional extra: `pip install 'egomono4d[viewer]'`).

Entities, on the `frame` timeline (and `time` in seconds):
    world/points              Points3D of the frame's valid pixels (coloured)
    world/camera              Transform3D (camera-to-world) + Pinhole (pixel K)
    world/camera/image        the RGB frame (when the output has frames)
    world/camera/depth        DepthImage (metres)
    world/camera_path/fNNNNNN LineStrips3D: the path's segment from frame NNNNNN-1 to NNNNNN, logged at frame NNNNNN
    world/tracks/fNNNNNN      LineStrips3D: each 3D-flow trajectory's segment into frame NNNNNN (from its previous
                              visible position), logged at frame NNNNNN
Each segment is logged once, at its frame, on an entity of its own: the viewer's latest-at query then shows every
segment up to the current frame — the path and the trajectories so far — while the recording grows as the clip's
visible track positions (not as T² re-logged prefixes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egomono4d.io.clip_result import ClipResult

EXTRA_HINT = "pip install 'egomono4d[viewer]'  (or: pip install rerun-sdk)"


class ViewerExtraMissing(RuntimeError):
    """The optional `viewer` extra (rerun-sdk) is not installed."""


def import_rerun():
    """The `rerun` module, or ViewerExtraMissing with the install command."""
    try:
        import rerun
    except ImportError:
        raise ViewerExtraMissing(
            f"the Rerun export needs the optional 'viewer' extra, which is not installed: {EXTRA_HINT}. "
            "Use --png for a static snapshot without any viewer."
        ) from None
    return rerun


def _set_time(stream, frame: int, seconds: float) -> None:
    if hasattr(stream, "set_time"):  # rerun >= 0.23
        stream.set_time("frame", sequence=frame)
        stream.set_time("time", duration=seconds)
    else:
        stream.set_time_sequence("frame", frame)
        stream.set_time_seconds("time", seconds)


def track_segments(tracks) -> tuple[np.ndarray, np.ndarray]:
    """(frames (S,) int64, segments (S, 2, 3)) of a `Tracks3D`'s world trajectories, in frame order: for every
    visible span position but each track's first, the segment from the track's previous visible position to it.
    Work and size are proportional to the visible positions."""
    visible = np.asarray(tracks.span_visible, bool)
    index = np.flatnonzero(visible)
    if index.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2, 3), np.float32)
    track, frame = tracks.spans.tracks()[index], tracks.spans.frames()[index]
    follows = track[1:] == track[:-1]  # packed track-major: the previous visible position of the same track
    xyz = np.asarray(tracks.span_xyz_world)[index]
    segments = np.stack([xyz[:-1][follows], xyz[1:][follows]], axis=1)
    frames = frame[1:][follows]
    order = np.argsort(frames, kind="stable")
    return frames[order], segments[order]


def export_rrd(clip: ClipResult, path: str | Path, *, stride: int = 2) -> Path:
    """Write the clip as a Rerun recording at `path` (.rrd); returns the path."""
    rr = import_rerun()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stream = rr.RecordingStream(application_id="egomono4d", recording_id=clip.key)
    stream.save(str(path))
    points, valid, times = clip.world_point_cloud(), clip.valid_mask(), clip.times()
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
    if clip.tracks is not None:
        seg_frames, segments = track_segments(clip.tracks)
    else:
        seg_frames, segments = np.zeros(0, np.int64), np.zeros((0, 2, 3), np.float32)
    for t in range(clip.num_frames):
        _set_time(stream, t, float(times[t]))
        sel = np.zeros_like(valid[t])
        sel[::stride, ::stride] = valid[t, ::stride, ::stride]
        colors = clip.frames[t][sel] if clip.frames is not None else None
        stream.log("world/points", rr.Points3D(points[t][sel], colors=colors))
        pose = clip.extrinsics[t]
        stream.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        stream.log("world/camera", rr.Pinhole(image_from_camera=clip.intrinsics[t], width=clip.width, height=clip.height))
        if clip.frames is not None:
            stream.log("world/camera/image", rr.Image(clip.frames[t]))
        stream.log("world/camera/depth", rr.DepthImage(clip.depths[t], meter=1.0))
        if t > 0:
            stream.log(f"world/camera_path/f{t:06d}", rr.LineStrips3D([clip.extrinsics[t - 1 : t + 1, :3, 3]]))
        first, stop = np.searchsorted(seg_frames, [t, t + 1])
        if stop > first:
            stream.log(f"world/tracks/f{t:06d}", rr.LineStrips3D(list(segments[first:stop])))
    stream.flush()
    return path
