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


def _safe(d: np.ndarray) -> np.ndarray:
    return d + (d == 0) * np.float32(1e-12)


def _intersect(kind: str, size: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) (inf on miss) and local normal (N, 3) of rays o + s d against one local primitive."""
    n = o.shape[0]
    if kind == "sphere":
        r = float(size[0])
        a = (d * d).sum(1)
        b = (o * d).sum(1)
        c = (o * o).sum(1) - r * r
        disc = b * b - a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        s = (-b - root) / a
        s = np.where((disc >= 0) & (s > _EPS), s, np.inf)
        normal = (o + np.where(np.isfinite(s), s, 0.0)[:, None] * d) / r
        return s, normal
    inv = 1.0 / _safe(d)
    t1 = (-size[None] - o) * inv
    t2 = (size[None] - o) * inv
    t_min = np.minimum(t1, t2)
    t_max = np.maximum(t1, t2)
    near_axis = t_min.argmax(1)
    far_axis = t_max.argmin(1)
    near = t_min[np.arange(n), near_axis]
    far = t_max[np.arange(n), far_axis]
    normal = np.zeros_like(o)
    if kind == "room":  # seen from inside: the exit face, inward normal
        s = np.where(far > _EPS, far, np.inf)
        normal[np.arange(n), far_axis] = -np.sign(d[np.arange(n), far_axis])
        return s, normal
    hit = (near <= far) & (near > _EPS)
    s = np.where(hit, near, np.inf)
    normal[np.arange(n), near_axis] = -np.sign(d[np.arange(n), near_axis])
    return s, normal


def bounding_radius(kind: str, size: np.ndarray) -> float:
    """Radius of a sphere about the local origin that contains the primitive."""
    return float(size[0]) if kind == "sphere" else float(np.linalg.norm(size))


def cast(
    scene: Scene, frame: int, origin: np.ndarray, directions: np.ndarray, *, surface: bool = True
) -> Hits:
    """Closest hit at `frame` of the rays `origin + s * directions` (origin (3,), directions (N, 3) world).

    Computed in float32 (depth error ~1e-7 relative). Rays that cannot reach a primitive's
    bounding sphere are culled before the exact test (the room, which contains the camera,
    is tested with every ray). With `surface=False` only distance and primitive are filled."""
    origin = np.asarray(origin, dtype=np.float32)
    directions = np.asarray(directions, dtype=np.float32)
    n = directions.shape[0]
    best = np.full(n, np.inf, dtype=np.float32)
    prim = np.full(n, -1, dtype=np.int64)
    normals_local = np.zeros((n, 3), dtype=np.float32)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    for index, p in enumerate(scene.primitives):
        pose = scene.primitive_pose(index, frame).astype(np.float32)
        rot, trans = pose[:3, :3], pose[:3, 3]
        to_centre = trans - origin
        radius = bounding_radius(p.kind, p.size)
        if p.kind == "room" or float(to_centre @ to_centre) <= radius * radius:
            idx = None
            d = directions
        else:
            along = unit @ to_centre
            perp2 = float(to_centre @ to_centre) - along * along
            idx = np.flatnonzero((along > -radius) & (perp2 <= radius * radius))
            if idx.size == 0:
                continue
            d = directions[idx]
        o_local = np.broadcast_to((origin - trans) @ rot, d.shape)
        s, normal = _intersect(p.kind, p.size.astype(np.float32), o_local, d @ rot)
        if idx is None:
            closer = s < best
            best = np.where(closer, s, best)
            prim[closer] = index
            normals_local[closer] = normal[closer]
        else:
            closer = s < best[idx]
            sub = idx[closer]
            best[sub] = s[closer]
            prim[sub] = index
            normals_local[sub] = normal[closer]
    local_points = np.zeros((n, 3), dtype=np.float32)
    normals = np.zeros((n, 3), dtype=np.float32)
    for index in np.unique(prim[prim >= 0]) if surface else ():
        sel = prim == index
        pose = scene.primitive_pose(int(index), frame).astype(np.float32)
        rot, trans = pose[:3, :3], pose[:3, 3]
        world = origin[None] + best[sel, None] * directions[sel]
        local_points[sel] = (world - trans[None]) @ rot
        nrm = normals_local[sel] @ rot.T
        normals[sel] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return Hits(distance=best, primitive=prim, local_points=local_points, normals=normals)


def camera_rays(
    camera_to_world: np.ndarray, intrinsics: np.ndarray, pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and world directions (N, 3) of the rays through continuous pixel positions
    `pixels` (N, 2) xy; directions are scaled so that the hit distance is the z-depth."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    d_cam = np.stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy, np.ones(len(pixels))], axis=1)
    directions = d_cam @ camera_to_world[:3, :3].T
    return camera_to_world[:3, 3].copy(), directions
