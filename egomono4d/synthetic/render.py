"""`render_clip`: ray-cast a synthetic egocentric clip with exact ground truth.

Ground truth is exact by construction: each pixel's ray hits a surface point with known local
coordinates on a known primitive; moving that point with its primitive's pose to another
frame and projecting it gives the flow / track position, and casting a ray through that
projected position in the other frame tells whether the point is visible there (same
primitive, same z-depth) — the occlusion-aware validity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from egomono4d.geometry import pixel_grid
from egomono4d.synthetic.config import SceneConfig
from egomono4d.synthetic.raycast import Hits, camera_rays, cast, rows_times
from egomono4d.synthetic.scene import Scene, build_scene, noise_rng

LIGHT_DIRECTION = np.array([0.3, 1.0, -0.4]) / np.linalg.norm([0.3, 1.0, -0.4])  # towards the light, world
TEXTURE_CONTRAST = 0.22
VISIBILITY_RTOL = 1e-4  # relative z-depth agreement for "the same point is visible"


@dataclass
class SyntheticClip:
    """A rendered clip of T frames at H×W with exact ground truth (float32 arrays, metres, pixels).

    frames:               (T, H, W, 3) uint8 RGB
    depth:                (T, H, W) float32 z-depth, metres
    intrinsics:           (3, 3) float32 pixel intrinsics (pixel centres at +0.5; cx = W/2)
    extrinsics:           (T, 4, 4) float32 camera-to-world (OpenCV camera), the world is the scene's
    dynamic_mask:         (T, H, W) bool, pixels showing a moving body
    body_ids:             (T, H, W) int8, moving body index per pixel, -1 on static surfaces
    flow_forward:         (T-1, H, W, 2) float32 pixels, frame t -> t+1 (xy)
    flow_backward:        (T-1, H, W, 2) float32 pixels, frame t+1 -> t
    flow_forward_valid:   (T-1, H, W) bool, the point is inside and visible (not occluded) in t+1
    flow_backward_valid:  (T-1, H, W) bool, the same for the backward flow in frame t
    query_points:         (N, 2) float32 pixel centres (xy) on `query_frame`, a track_grid² grid
    query_frame:          int, frame of the queries
    tracks_2d:            (T, N, 2) float32 pixel positions of the tracked surface points
    tracks_visible:       (T, N) bool, inside the image and not occluded
    tracks_3d:            (T, N, 3) float32 world positions (move with their body)
    tracks_depth:         (T, N) float32 z-depth of each track point in each frame's camera
    body_poses:           (K, T, 4, 4) float32 local-to-world poses of the moving bodies
    scene_extent:         float, metres: diagonal of the bounding box of all visible points
    fps:                  float
    """

    frames: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    dynamic_mask: np.ndarray
    body_ids: np.ndarray
    flow_forward: np.ndarray
    flow_backward: np.ndarray
    flow_forward_valid: np.ndarray
    flow_backward_valid: np.ndarray
    query_points: np.ndarray
    query_frame: int
    tracks_2d: np.ndarray
    tracks_visible: np.ndarray
    tracks_3d: np.ndarray
    tracks_depth: np.ndarray
    body_poses: np.ndarray
    scene_extent: float
    fps: float
    config: SceneConfig
    seed: int

    @property
    def num_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def height(self) -> int:
        return self.frames.shape[1]

    @property
    def width(self) -> int:
        return self.frames.shape[2]

    @property
    def dynamic_fraction(self) -> float:
        """Share of all pixels of the clip that show a moving body."""
        return float(self.dynamic_mask.mean())

    @property
    def intrinsics_normalized(self) -> np.ndarray:
        """(3, 3) normalized intrinsics (fx/W, fy/H, cx/W, cy/H)."""
        k = self.intrinsics.astype(np.float64).copy()
        k[0] /= self.width
        k[1] /= self.height
        return k.astype(np.float32)


def _shade(scene: Scene, hits: Hits, pixel_size: np.ndarray) -> np.ndarray:
    """(N, 3) linear RGB in [0, 1]: band-limited texture (high frequencies faded by the pixel
    footprint `pixel_size` (N,) metres, against aliasing) times Lambert + ambient lighting."""
    colour = np.zeros((hits.primitive.shape[0], 3))
    for index in np.unique(hits.primitive[hits.primitive >= 0]):
        sel = hits.primitive == index
        tex = scene.primitives[int(index)].texture
        freqs = tex.frequencies.astype(np.float32)
        phase = rows_times(hits.local_points[sel], freqs.T) + tex.phases[None].astype(np.float32)
        # Gaussian fade of the waves whose wavelength nears the pixel footprint (anti-aliasing)
        arg = (0.6 * pixel_size[sel])[:, None] * np.linalg.norm(freqs, axis=1)[None]
        weight = tex.amplitudes.astype(np.float32)[None] * np.exp(np.float32(-0.5) * arg * arg)
        offset = rows_times(np.sin(phase) * weight, tex.channel_mix.astype(np.float32))
        colour[sel] = tex.base[None] + TEXTURE_CONTRAST * offset
    lambert = np.clip(rows_times(hits.normals, LIGHT_DIRECTION), 0.0, 1.0)
    return np.clip(colour * (0.6 + 0.4 * lambert)[:, None], 0.0, 1.0)


def _move(scene: Scene, hits: Hits, frame: int) -> np.ndarray:
    """(N, 3) world positions at `frame` of the surface points in `hits` (they move with their primitive)."""
    prim, local = hits.primitive, hits.local_points
    out = np.full((prim.shape[0], 3), np.nan, dtype=np.float32)
    for index in np.unique(prim[prim >= 0]):
        sel = prim == index
        pose = scene.primitive_pose(int(index), frame).astype(np.float32)
        out[sel] = rows_times(local[sel], pose[:3, :3].T) + pose[:3, 3][None]
    return out


def _observe(
    scene: Scene, frame: int, points: np.ndarray, primitive: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project world `points` (N, 3) of `primitive` (N,) into camera `frame`.

    Returns pixel xy (N, 2), z-depth (N,), visible (N,) = in front, inside the image and the ray
    through the projection hits the same primitive at the same depth (not occluded)."""
    c2w = scene.camera_poses[frame]
    cam = rows_times(points.astype(np.float64) - c2w[:3, 3][None], c2w[:3, :3])
    z = cam[:, 2]
    k = scene.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.stack([k[0, 0] * cam[:, 0] / z + k[0, 2], k[1, 1] * cam[:, 1] / z + k[1, 2]], axis=1)
    inside = (z > 1e-6) & (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
    inside &= np.isfinite(xy).all(1) & (primitive >= 0)
    visible = np.zeros(points.shape[0], dtype=bool)
    idx = np.flatnonzero(inside)
    if idx.size:
        origin, directions = camera_rays(c2w, k, xy[idx])
        hits = cast(scene, frame, origin, directions, surface=False, skip_room=True)
        z_idx = z[idx]
        own = primitive[idx]
        on_room = np.array([p.kind == "room" for p in scene.primitives])[own]
        # a point on the room is visible iff nothing is hit before it; any other point iff the
        # first non-room hit is its own primitive at its own depth (convex shapes self-occlude)
        unobstructed = ~(hits.distance < z_idx * (1.0 - VISIBILITY_RTOL))
        same = (hits.primitive == own) & (np.abs(hits.distance - z_idx) <= VISIBILITY_RTOL * z_idx)
        visible[idx] = np.where(on_room, unobstructed, same)
    return xy, z, visible


def render_clip(config: SceneConfig | None = None, seed: int = 0) -> SyntheticClip:
    """Render the clip of (config, seed); deterministic: the same inputs give identical arrays."""
    config = config or SceneConfig()
    if not isinstance(config, SceneConfig):
        raise TypeError(f"render_clip: config must be a SceneConfig, got {type(config).__name__}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"render_clip: seed={seed!r} must be a non-negative int")
    seed = int(seed)
    scene = build_scene(config, seed)
    t_count, h, w = config.num_frames, config.height, config.width
    pixels = pixel_grid(h, w, normalized=False, dtype=torch.float64).reshape(-1, 2).numpy()  # (H·W, 2) xy
    fx = scene.intrinsics[0, 0]
    body_of_prim = np.array([p.body for p in scene.primitives] + [-1], dtype=np.int64)

    frames = np.zeros((t_count, h, w, 3), dtype=np.uint8)
    depth = np.zeros((t_count, h, w), dtype=np.float32)
    body_ids = np.zeros((t_count, h, w), dtype=np.int8)
    flow_fw = np.zeros((t_count - 1, h, w, 2), dtype=np.float32)
    flow_bw = np.zeros((t_count - 1, h, w, 2), dtype=np.float32)
    valid_fw = np.zeros((t_count - 1, h, w), dtype=bool)
    valid_bw = np.zeros((t_count - 1, h, w), dtype=bool)
    noise = noise_rng(seed)
    low, high = np.full(3, np.inf), np.full(3, -np.inf)

    previous: Hits | None = None
    for t in range(t_count):
        origin, directions = camera_rays(scene.camera_poses[t], scene.intrinsics, pixels)
        hits = cast(scene, t, origin, directions)
        if (hits.primitive < 0).any():
            raise RuntimeError("render_clip: a camera ray escaped the room (camera outside the scene)")
        depth[t] = hits.distance.reshape(h, w)
        body_ids[t] = body_of_prim[hits.primitive].reshape(h, w)
        rgb = _shade(scene, hits, hits.distance / fx) * 255.0
        if config.image_noise > 0:
            rgb = rgb + noise.normal(0.0, config.image_noise, size=rgb.shape)
        frames[t] = np.clip(np.round(rgb), 0, 255).astype(np.uint8).reshape(h, w, 3)
        world = origin[None] + hits.distance[:, None] * directions
        low, high = np.minimum(low, world.min(0)), np.maximum(high, world.max(0))
        if previous is not None:
            # forward t-1 -> t: points of frame t-1 moved to frame t and observed there
            xy, _, vis = _observe(scene, t, _move(scene, previous, t), previous.primitive, h, w)
            flow_fw[t - 1] = (xy - pixels).reshape(h, w, 2)
            valid_fw[t - 1] = vis.reshape(h, w)
            xy, _, vis = _observe(scene, t - 1, _move(scene, hits, t - 1), hits.primitive, h, w)
            flow_bw[t - 1] = (xy - pixels).reshape(h, w, 2)
            valid_bw[t - 1] = vis.reshape(h, w)
        previous = hits

    # tracks of a grid of pixel centres on the query frame
    q = config.query_frame_index
    g = config.track_grid
    cols = np.floor((np.arange(g) + 0.5) * w / g) + 0.5
    rows = np.floor((np.arange(g) + 0.5) * h / g) + 0.5
    gy, gx = np.meshgrid(rows, cols, indexing="ij")
    query = np.stack([gx.ravel(), gy.ravel()], axis=1)
    origin, directions = camera_rays(scene.camera_poses[q], scene.intrinsics, query)
    query_hits = cast(scene, q, origin, directions)
    n = query.shape[0]
    tracks_2d = np.zeros((t_count, n, 2), dtype=np.float32)
    tracks_3d = np.zeros((t_count, n, 3), dtype=np.float32)
    tracks_depth = np.zeros((t_count, n), dtype=np.float32)
    tracks_visible = np.zeros((t_count, n), dtype=bool)
    for t in range(t_count):
        points = _move(scene, query_hits, t)
        xy, z, vis = _observe(scene, t, points, query_hits.primitive, h, w)
        tracks_2d[t], tracks_3d[t], tracks_depth[t], tracks_visible[t] = xy, points, z, vis

    return SyntheticClip(
        frames=frames,
        depth=depth,
        intrinsics=scene.intrinsics.astype(np.float32),
        extrinsics=scene.camera_poses.astype(np.float32),
        dynamic_mask=body_ids >= 0,
        body_ids=body_ids,
        flow_forward=flow_fw,
        flow_backward=flow_bw,
        flow_forward_valid=valid_fw,
        flow_backward_valid=valid_bw,
        query_points=query.astype(np.float32),
        query_frame=q,
        tracks_2d=tracks_2d,
        tracks_visible=tracks_visible,
        tracks_3d=tracks_3d,
        tracks_depth=tracks_depth,
        body_poses=scene.body_poses.astype(np.float32).reshape(config.num_moving_bodies, t_count, 4, 4),
        scene_extent=float(np.linalg.norm(high - low)),
        fps=float(config.fps),
        config=config,
        seed=seed,
    )
