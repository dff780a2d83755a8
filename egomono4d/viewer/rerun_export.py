"""Rerun `.rrd` export of one clip (needs the optional extra: `pip install 'egomono4d[viewer]'`).

Entities, on the `frame` timeline (and `time` in seconds):
    world/points              Points3D of the frame's valid pixels (coloured)
    world/camera              Transform3D (camera-to-world) + Pinhole (pixel K)
    world/camera/image        the RGB frame (when the output has frames)
    world/camera/depth        DepthImage (metres)
    world/camera_path         LineStrips3D of the path so far
    world/tracks              LineStrips3D of the 3D-flow trajectories so far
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


def export_rrd(clip: ClipResult, path: str | Path, *, stride: int = 2) -> Path:
    """Write the clip as a Rerun recording at `path` (.rrd); returns the path."""
    rr = import_rerun()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stream = rr.RecordingStream(application_id="egomono4d", recording_id=clip.key)
    stream.save(str(path))
    points, valid, times = clip.world_point_cloud(), clip.valid_mask(), clip.times()
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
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
        stream.log("world/camera_path", rr.LineStrips3D([clip.extrinsics[: t + 1, :3, 3]]))
        if clip.tracks_3d is not None:
            strips = [clip.tracks_3d[: t + 1, n][clip.tracks_visible[: t + 1, n]] for n in range(clip.tracks_3d.shape[1])]
            stream.log("world/tracks", rr.LineStrips3D([s for s in strips if len(s) >= 2]))
    stream.flush()
    return path
