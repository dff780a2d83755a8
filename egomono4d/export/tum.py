"""TUM RGB-D trajectory files: one line `timestamp tx ty tz qx qy qz qw` per frame.

The pose is camera-to-world (the camera's position and orientation in the world), which
is what the TUM benchmark tools (and evo) expect.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egomono4d.export.rotation import quaternion_to_rotation, rotation_to_quaternion


def write_tum(path: str | Path, timestamps: np.ndarray, camera_to_world: np.ndarray) -> Path:
    """Write (T,) seconds and (T, 4, 4) camera-to-world poses as a TUM trajectory file."""
    timestamps = np.asarray(timestamps, dtype=np.float64)
    poses = np.asarray(camera_to_world, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or timestamps.shape != (poses.shape[0],):
        raise ValueError(f"write_tum: need (T,) timestamps and (T, 4, 4) poses, got {timestamps.shape}, {poses.shape}")
    quats = rotation_to_quaternion(poses[:, :3, :3])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world)"]
    for t, pose, q in zip(timestamps, poses, quats):
        values = [*pose[:3, 3], *q]
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9g}" for v in values))
    path.write_text("\n".join(lines) + "\n")
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory → ((T,) timestamps, (T, 4, 4) camera-to-world poses)."""
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{number}: a TUM line has 8 numbers, found {len(fields)}")
        rows.append([float(f) for f in fields])
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, 3] = data[:, 1:4]
    poses[:, :3, :3] = quaternion_to_rotation(data[:, 4:8])
    return data[:, 0], poses
