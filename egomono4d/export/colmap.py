"""COLMAP text models (`cameras.txt`, `images.txt`, `points3D.txt`) from a reconstructed clip.

COLMAP's poses differ from ours and are converted here: they are **world-to-camera**
(`QW QX QY QZ TX TY TZ` of `x_cam = R x_world + t`). Its pixel coordinates are ours: the
upper-left corner of the image is (0, 0) and the centre of the first pixel is (0.5, 0.5)
(COLMAP's documentation, "Camera models"), so principal points and 2D observations are
written as they are, unshifted.
Points: each static 3D track becomes one 3D point (its mean world position over the frames
where it is visible, in front of the camera and inside the image), observed in every such
frame at its 2D track position, so bundle adjustment can run on the model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egomono4d.export.rotation import quaternion_to_rotation, rotation_to_quaternion


@dataclass
class ColmapModel:
    """An in-memory COLMAP model in *our* conventions (for reading back and comparing).

    intrinsics: (C, 3, 3) pixel K (centres at i + 0.5); image_camera: (T,) camera index per image
    camera_to_world: (T, 4, 4); names: image file names
    points: (P, 3) world; colors: (P, 3) uint8; observations: per point, list of (image index, xy pixels)
    """

    width: int
    height: int
    intrinsics: np.ndarray
    image_camera: np.ndarray
    camera_to_world: np.ndarray
    names: list[str]
    points: np.ndarray
    colors: np.ndarray
    observations: list[list[tuple[int, np.ndarray]]]


def write_colmap_text(
    directory: str | Path,
    intrinsics: np.ndarray,
    camera_to_world: np.ndarray,
    width: int,
    height: int,
    names: list[str],
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    observations: list[list[tuple[int, np.ndarray]]] | None = None,
    share_tolerance: float = 1e-6,
) -> list[Path]:
    """Write a COLMAP text model. Inputs in our conventions (see `ColmapModel`).

    Frames whose intrinsics agree within `share_tolerance` pixels share one PINHOLE camera.
    """
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    poses = np.asarray(camera_to_world, dtype=np.float64)
    t = poses.shape[0]
    if intrinsics.shape != (t, 3, 3) or len(names) != t:
        raise ValueError(f"write_colmap_text: need ({t}, 3, 3) intrinsics and {t} names")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    cameras: list[np.ndarray] = []
    image_camera = np.zeros(t, dtype=np.int64)
    for index, k in enumerate(intrinsics):
        match = next((c for c, kc in enumerate(cameras) if np.abs(kc - k).max() <= share_tolerance), None)
        if match is None:
            cameras.append(k)
            match = len(cameras) - 1
        image_camera[index] = match
    camera_lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[] (PINHOLE: fx fy cx cy)"]
    for c, k in enumerate(cameras):
        params = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
        camera_lines.append(f"{c + 1} PINHOLE {width} {height} " + " ".join(f"{v:.17g}" for v in params))

    points = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.full((len(points), 3), 128, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    observations = observations or [[] for _ in range(len(points))]
    if len(observations) != len(points) or len(colors) != len(points):
        raise ValueError("write_colmap_text: points, colors and observations differ in length")
    per_image: list[list[tuple[float, float, int]]] = [[] for _ in range(t)]
    point_tracks: list[list[tuple[int, int]]] = []
    for p, obs in enumerate(observations):
        track = []
        for image, xy in obs:
            track.append((int(image) + 1, len(per_image[image])))
            per_image[image].append((float(xy[0]), float(xy[1]), p + 1))
        point_tracks.append(track)

    world_to_camera = np.linalg.inv(poses)
    quats = rotation_to_quaternion(world_to_camera[:, :3, :3])  # (qx, qy, qz, qw)
    image_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME  (world-to-camera)",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)  (pixels, first pixel centre at (0.5, 0.5))",
    ]
    for i in range(t):
        qx, qy, qz, qw = quats[i]
        tx, ty, tz = world_to_camera[i, :3, 3]
        values = " ".join(f"{v:.17g}" for v in (qw, qx, qy, qz, tx, ty, tz))
        image_lines.append(f"{i + 1} {values} {image_camera[i] + 1} {names[i]}")
        image_lines.append(" ".join(f"{x:.10f} {y:.10f} {pid}" for x, y, pid in per_image[i]))

    point_lines = ["# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for p in range(len(points)):
        x, y, z = points[p]
        r, g, b = (int(v) for v in colors[p])
        track = " ".join(f"{image} {idx}" for image, idx in point_tracks[p])
        point_lines.append(f"{p + 1} {x:.17g} {y:.17g} {z:.17g} {r} {g} {b} 0 {track}")

    written = []
    for name, lines in (("cameras.txt", camera_lines), ("images.txt", image_lines), ("points3D.txt", point_lines)):
        path = directory / name
        path.write_text("\n".join(lines) + "\n")
        written.append(path)
    return written


def read_colmap_text(directory: str | Path) -> ColmapModel:
    """Read a COLMAP text model (PINHOLE/SIMPLE_PINHOLE cameras) back into our conventions."""
    directory = Path(directory)
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory}: missing {name} (not a COLMAP text model)")
    camera_ids: dict[int, int] = {}
    intrinsics, width, height = [], 0, 0
    for line in _data_lines(directory / "cameras.txt"):
        words = line.split()
        model, width, height = words[1], int(words[2]), int(words[3])
        params = [float(v) for v in words[4:]]
        if model == "PINHOLE":
            fx, fy, cx, cy = params
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = params
            fy = fx
        else:
            raise ValueError(f"{directory / 'cameras.txt'}: camera model {model} not supported")
        camera_ids[int(words[0])] = len(intrinsics)
        intrinsics.append([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    image_lines = [line for line in (directory / "images.txt").read_text().splitlines() if not line.startswith("#")]
    image_ids: dict[int, int] = {}
    poses, names, cams, points2d = [], [], [], []
    for header, obs in zip(image_lines[0::2], image_lines[1::2]):
        words = header.split()
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in words[1:8])
        w2c = np.eye(4)
        w2c[:3, :3] = quaternion_to_rotation(np.array([qx, qy, qz, qw]))
        w2c[:3, 3] = (tx, ty, tz)
        image_ids[int(words[0])] = len(poses)
        poses.append(np.linalg.inv(w2c))
        cams.append(camera_ids[int(words[8])])
        names.append(words[9])
        values = obs.split()
        points2d.append([(float(values[k]), float(values[k + 1])) for k in range(0, len(values), 3)])
    pts, cols, observations = [], [], []
    for line in _data_lines(directory / "points3D.txt"):
        words = line.split()
        pts.append([float(v) for v in words[1:4]])
        cols.append([int(v) for v in words[4:7]])
        track = [int(v) for v in words[8:]]
        obs = []
        for k in range(0, len(track), 2):
            image = image_ids[track[k]]
            obs.append((image, np.array(points2d[image][track[k + 1]])))
        observations.append(obs)
    return ColmapModel(
        width=width,
        height=height,
        intrinsics=np.asarray(intrinsics, dtype=np.float64),
        image_camera=np.asarray(cams, dtype=np.int64),
        camera_to_world=np.asarray(poses, dtype=np.float64),
        names=names,
        points=np.asarray(pts, dtype=np.float64).reshape(-1, 3),
        colors=np.asarray(cols, dtype=np.uint8).reshape(-1, 3),
        observations=observations,
    )


def _data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
