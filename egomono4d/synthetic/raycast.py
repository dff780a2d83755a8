"""Vectorized ray casting against the scene's primitives (numpy, float64).

Rays are `origin + s * direction` with *unnormalized* directions; with directions of the
form `R_wc @ (x_n, y_n, 1)` the hit parameter `s` is exactly the z-depth in that camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egomono4d.synthetic.scene import Scene

_EPS = 1e-9


@dataclass
class Hits:
    """Per ray: distance s (N,) (inf on a miss), primitive index (N,) int (-1 on a miss),
    local-frame hit point (N, 3), world-frame unit normal (N, 3)."""

    distance: np.ndarray
    primitive: np.ndarray
    local_points: np.ndarray
    normals: np.ndarray


_SINGLE_THREAD_MNK = 200_000  # below OpenBLAS' multithreading threshold for one GEMM call


def rows_times(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`a (N, k) @ b (k, m)` (or `@ b (k,)`) in row chunks small enough that BLAS stays on one
    thread: threading these thin products only slows them down and oversubscribes shared cores."""
    cols = b.shape[1] if b.ndim == 2 else 1
    rows = max(256, _SINGLE_THREAD_MNK // max(1, a.shape[1] * cols))
    if a.shape[0] <= rows:
        return a @ b
    return np.concatenate([a[i : i + rows] @ b for i in range(0, a.shape[0], rows)])


def _safe(d: np.ndarray) -> np.ndarray:
    return d + (d == 0) * np.float32(1e-12)


def _intersect(
    kind: str, size: np.ndarray, o: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """Hit distance (N,) (inf on a miss) of rays o + s d (o (3,), d (N, 3), local frame) against one
    primitive, and for boxes / the room the axis (N,) of the face that is hit (None for spheres)."""
    if kind == "sphere":
        r = float(size[0])
        a = np.einsum("ij,ij->i", d, d)
        b = rows_times(d, o)
        disc = b * b - a * (float(o @ o) - r * r)
        s = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        return np.where((disc >= 0) & (s > _EPS), s, np.inf), None
    inv = 1.0 / _safe(d)
    half = np.copysign(size[None], d)  # the face each axis' slab is left through
    far3 = (half - o) * inv
    far_axis = far3.argmin(1)
    far = np.take_along_axis(far3, far_axis[:, None], 1)[:, 0]
    if kind == "room":  # seen from inside: the exit face
        return np.where(far > _EPS, far, np.inf), far_axis
    near3 = (-half - o) * inv
    near_axis = near3.argmax(1)
    near = np.take_along_axis(near3, near_axis[:, None], 1)[:, 0]
    return np.where((near <= far) & (near > _EPS), near, np.inf), near_axis


def _local_normals(
    kind: str, size: np.ndarray, points: np.ndarray, d: np.ndarray, axis: np.ndarray | None
) -> np.ndarray:
    """Local unit normals (N, 3) facing the ray at hit points (sphere: outward; box/room: ∓ face axis)."""
    if kind == "sphere":
        return points / float(size[0])
    normals = np.zeros_like(points)
    rows = np.arange(points.shape[0])
    normals[rows, axis] = -np.sign(d[rows, axis])
    return normals


def bounding_radius(kind: str, size: np.ndarray) -> float:
    """Radius of a sphere about the local origin that contains the primitive."""
    return float(size[0]) if kind == "sphere" else float(np.linalg.norm(size))


def cast(
    scene: Scene,
    frame: int,
    origin: np.ndarray,
    directions: np.ndarray,
    *,
    surface: bool = True,
    skip_room: bool = False,
) -> Hits:
    """Closest hit at `frame` of the rays `origin + s * directions` (origin (3,), directions (N, 3) world).

    Computed in float32 (depth error ~1e-7 relative). Rays that cannot reach a primitive's
    bounding sphere are culled before the exact test (the room, which contains the camera,
    is tested with every ray). With `surface=False` only distance and primitive are filled.
    `skip_room=True` leaves the room out (it encloses everything, so it never occludes: enough
    for visibility tests); rays that would only hit the room then report a miss."""
    origin = np.asarray(origin, dtype=np.float32)
    directions = np.asarray(directions, dtype=np.float32)
    n = directions.shape[0]
    best = np.full(n, np.inf, dtype=np.float32)
    prim = np.full(n, -1, dtype=np.int64)
    local_points = np.zeros((n, 3), dtype=np.float32)
    normals = np.zeros((n, 3), dtype=np.float32)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    for index, p in enumerate(scene.primitives):
        if skip_room and p.kind == "room":
            continue
        pose = scene.primitive_pose(index, frame).astype(np.float32)
        rot, trans = pose[:3, :3], pose[:3, 3]
        to_centre = trans - origin
        radius = bounding_radius(p.kind, p.size)
        if p.kind == "room" or float(to_centre @ to_centre) <= radius * radius:
            idx = None
            d = directions
        else:
            along = rows_times(unit, to_centre)
            perp2 = float(to_centre @ to_centre) - along * along
            idx = np.flatnonzero((along > -radius) & (perp2 <= radius * radius))
            if idx.size == 0:
                continue
            d = directions[idx]
        size = p.size.astype(np.float32)
        o_local = (origin - trans) @ rot
        d_local = rows_times(d, rot)
        s, axis = _intersect(p.kind, size, o_local, d_local)
        closer = s < (best if idx is None else best[idx])
        target = closer if idx is None else idx[closer]
        s_c = s[closer]
        best[target] = s_c
        prim[target] = index
        if surface:
            d_c = d_local[closer]
            points = o_local[None] + s_c[:, None] * d_c
            local_points[target] = points
            normals[target] = rows_times(
                _local_normals(p.kind, size, points, d_c, None if axis is None else axis[closer]), rot.T
            )
    return Hits(distance=best, primitive=prim, local_points=local_points, normals=normals)


def camera_rays(
    camera_to_world: np.ndarray, intrinsics: np.ndarray, pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and world directions (N, 3) of the rays through continuous pixel positions
    `pixels` (N, 2) xy; directions are scaled so that the hit distance is the z-depth."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    d_cam = np.stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy, np.ones(len(pixels))], axis=1)
    directions = rows_times(d_cam, camera_to_world[:3, :3].T)
    return camera_to_world[:3, 3].copy(), directions
