"""A small exact scene for correspondence tests and the bench's fallback: a textured ground-truth
world of planes seen by a moving camera.

The background is the textured wall z = `background_depth` and the textured floor y =
`floor_height` (world frame = camera 0's frame; y points down) — two planes, so the static scene
is not a single homography (which would make the fundamental matrix degenerate); a textured square patch on the nearer plane z = `object_depth` slides with its own
velocity (the dynamic object). Every quantity is analytic: z-depth (metres), pixel intrinsics,
camera-to-world poses, flow in pixels (forward[t]: t → t+1), dynamic mask and 2D/3D tracks with
occlusion-aware visibility. The field names match `egomono4d.synthetic.SyntheticClip`, so the
bench consumes either.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .sampling import pixel_centres


@dataclass
class PlanarSceneConfig:
    """Image size (pixels), clip length, camera path (metres, degrees per frame) and the moving patch."""

    height: int = 96
    width: int = 128
    num_frames: int = 8
    focal: float | None = None  # pixels; default 0.8 × width
    background_depth: float = 4.0
    floor_height: float | None = 0.8  # metres below camera 0 (world +y); None: no floor
    camera_velocity: tuple[float, float, float] = (0.03, 0.01, 0.02)  # metres per frame, world axes
    yaw_per_frame_deg: float = 0.15
    with_object: bool = True
    object_depth: float = 2.5
    object_size: float = 0.7  # side length, metres
    object_start: tuple[float, float] = (-0.2, 0.0)  # centre (x, y) in world metres
    object_velocity: tuple[float, float] = (0.05, -0.04)  # metres per frame
    texture_pixels_per_metre: float = 160.0


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, size, 3) uint8 multi-scale noise with strong texture at every scale."""
    image = np.zeros((size, size, 3), np.float32)
    for step, gain in ((1, 0.35), (4, 0.4), (12, 0.5)):
        small = rng.standard_normal((size // step + 2, size // step + 2, 3), dtype=np.float32)
        small = cv2.GaussianBlur(small, (0, 0), 1.5)
        layer = cv2.resize(small, (size + 2 * step, size + 2 * step), interpolation=cv2.INTER_CUBIC)[step:-step, step:-step]
        image += gain * layer / (layer.std() + 1e-6)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


@dataclass
class PlanarScene:
    """Ground truth of one rendered clip (see the module docstring for frames and units).

    frames (T,H,W,3) uint8; depth (T,H,W) float32 z-depth metres; intrinsics (3,3) pixels;
    extrinsics (T,4,4) camera-to-world; dynamic_mask (T,H,W) bool; flow_forward / flow_backward
    (T-1,H,W,2) pixels with flow_forward_valid / flow_backward_valid (T-1,H,W) bool (target inside
    the image and not occluded); world_points (T,H,W,3) world metres.
    """

    config: PlanarSceneConfig
    frames: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    dynamic_mask: np.ndarray
    flow_forward: np.ndarray
    flow_backward: np.ndarray
    flow_forward_valid: np.ndarray
    flow_backward_valid: np.ndarray
    world_points: np.ndarray

    def object_offset(self, t: float) -> np.ndarray:
        """(3,) world displacement of the patch between frame 0 and frame t."""
        vx, vy = self.config.object_velocity
        return np.array([vx * t, vy * t, 0.0])

    def project(self, points: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) into frame t -> (pixels (..., 2), z-depth (...))."""
        world_to_cam = np.linalg.inv(self.extrinsics[t])
        cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        z = cam[..., 2]
        uvw = cam @ self.intrinsics.T
        return uvw[..., :2] / np.maximum(z[..., None], 1e-9), z

    def object_covers(self, pixels: np.ndarray, t: int) -> np.ndarray:
        """(...) bool: the patch is what frame t sees at `pixels` (..., 2)."""
        if not self.config.with_object:
            return np.zeros(pixels.shape[:-1], bool)
        _, hit = _object_hit(self.config, self.intrinsics, self.extrinsics[t], pixels, t)
        return hit

    def tracks(self, query_points: np.ndarray, query_frame: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact tracks of `query_points` (N, 2) pixels of frame `query_frame`.

        -> positions (T, N, 2) pixels, visible (T, N) bool (inside the image, in front, not
        occluded by the patch), points (T, N, 3) world metres.
        """
        cfg, q = self.config, int(query_frame)
        query_points = np.asarray(query_points, np.float64)
        h, w = cfg.height, cfg.width
        xs = np.clip(np.floor(query_points[:, 0]).astype(int), 0, w - 1)
        ys = np.clip(np.floor(query_points[:, 1]).astype(int), 0, h - 1)
        on_object = self.dynamic_mask[q, ys, xs]
        x_obj, hit_obj = _object_hit(cfg, self.intrinsics, self.extrinsics[q], query_points, q)
        x_bg = _background_hit(cfg, self.intrinsics, self.extrinsics[q], query_points)
        on_object = on_object & hit_obj if cfg.with_object else np.zeros_like(on_object)
        start = np.where(on_object[:, None], x_obj, x_bg)
        positions, visible, points = [], [], []
        for t in range(cfg.num_frames):
            pts = start + on_object[:, None] * (self.object_offset(t) - self.object_offset(q))
            uv, z = self.project(pts, t)
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            hidden = ~on_object & self.object_covers(uv, t)
            positions.append(uv)
            visible.append(inside & ~hidden)
            points.append(pts)
        return np.stack(positions).astype(np.float32), np.stack(visible), np.stack(points).astype(np.float32)


def _rays(intrinsics: np.ndarray, c2w: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World ray directions (..., 3) with camera z-component 1 (so the ray length parameter is z-depth)."""
    homogeneous = np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=-1)
    cam = homogeneous @ np.linalg.inv(intrinsics).T
    return cam @ c2w[:3, :3].T


def _background_hit(cfg: PlanarSceneConfig, intrinsics, c2w, pixels) -> np.ndarray:
    return _background_hit_planes(cfg, intrinsics, c2w, pixels)[0]


def _background_hit_planes(cfg: PlanarSceneConfig, intrinsics, c2w, pixels) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) where rays first meet the wall or the floor, and (...) bool on the floor."""
    rays, centre = _rays(intrinsics, c2w, pixels), c2w[:3, 3]
    lam = (cfg.background_depth - centre[2]) / rays[..., 2]
    on_floor = np.zeros(lam.shape, bool)
    if cfg.floor_height is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_floor = (cfg.floor_height - centre[1]) / rays[..., 1]
        on_floor = (rays[..., 1] > 0) & (lam_floor > 0) & (lam_floor < lam)
        lam = np.where(on_floor, lam_floor, lam)
    return centre + lam[..., None] * rays, on_floor


def _object_hit(cfg: PlanarSceneConfig, intrinsics, c2w, pixels, t: float) -> tuple[np.ndarray, np.ndarray]:
    rays, centre = _rays(intrinsics, c2w, pixels), c2w[:3, 3]
    lam = (cfg.object_depth - centre[2]) / rays[..., 2]
    points = centre + lam[..., None] * rays
    cx = cfg.object_start[0] + cfg.object_velocity[0] * t
    cy = cfg.object_start[1] + cfg.object_velocity[1] * t
    half = cfg.object_size / 2
    hit = (lam > 0) & (np.abs(points[..., 0] - cx) < half) & (np.abs(points[..., 1] - cy) < half)
    return points, hit


def _camera_pose(cfg: PlanarSceneConfig, t: int) -> np.ndarray:
    yaw = np.deg2rad(cfg.yaw_per_frame_deg * t)
    pitch = np.deg2rad(0.4 * cfg.yaw_per_frame_deg * t)
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    pose = np.eye(4)
    pose[:3, :3] = ry @ rx
    pose[:3, 3] = np.asarray(cfg.camera_velocity) * t
    return pose


def _sample_texture(texture: np.ndarray, xy_metres: np.ndarray, pixels_per_metre: float) -> np.ndarray:
    size = texture.shape[0]
    map_xy = (xy_metres * pixels_per_metre + size / 2).astype(np.float32)
    return cv2.remap(texture, map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def render_planar_scene(cfg: PlanarSceneConfig | None = None, seed: int = 0) -> PlanarScene:
    """Render the clip of `cfg` with textures drawn from `seed` (deterministic)."""
    cfg = cfg or PlanarSceneConfig()
    rng = np.random.default_rng(seed)
    h, w, n = cfg.height, cfg.width, cfg.num_frames
    focal = cfg.focal or 0.8 * w
    intrinsics = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    extrinsics = np.stack([_camera_pose(cfg, t) for t in range(n)])
    background = _texture(rng, 1536)
    patch = _texture(rng, 512)
    floor = _texture(rng, 1536)
    grid = pixel_centres(h, w).astype(np.float64)
    frames, depth, dynamic, world = [], [], [], []
    for t in range(n):
        x_bg, on_floor = _background_hit_planes(cfg, intrinsics, extrinsics[t], grid)
        colour = _sample_texture(background, x_bg[..., :2], cfg.texture_pixels_per_metre)
        floor_colour = _sample_texture(floor, x_bg[..., [0, 2]] - 2.0, cfg.texture_pixels_per_metre)
        colour = np.where(on_floor[..., None], floor_colour, colour)
        points = x_bg
        hit = np.zeros((h, w), bool)
        if cfg.with_object:
            x_obj, hit = _object_hit(cfg, intrinsics, extrinsics[t], grid, t)
            local = x_obj[..., :2] - np.asarray(cfg.object_start) - np.asarray(cfg.object_velocity) * t
            obj_colour = _sample_texture(patch, local, 2 * cfg.texture_pixels_per_metre)
            colour = np.where(hit[..., None], obj_colour, colour)
            points = np.where(hit[..., None], x_obj, x_bg)
        cam = (points - extrinsics[t][:3, 3]) @ extrinsics[t][:3, :3]
        frames.append(colour)
        depth.append(cam[..., 2])
        dynamic.append(hit)
        world.append(points)
    scene = PlanarScene(
        cfg, np.stack(frames), np.stack(depth).astype(np.float32), intrinsics, extrinsics,
        np.stack(dynamic), np.zeros((0,)), np.zeros((0,)), np.zeros((0,)), np.zeros((0,)),
        np.stack(world).astype(np.float32),
    )
    fwd, fwd_ok, bwd, bwd_ok = [], [], [], []
    for t in range(n - 1):
        for src, dst, flows, oks in ((t, t + 1, fwd, fwd_ok), (t + 1, t, bwd, bwd_ok)):
            pts = scene.world_points[src].astype(np.float64) + scene.dynamic_mask[src][..., None] * (
                scene.object_offset(dst) - scene.object_offset(src)
            )
            uv, z = scene.project(pts, dst)
            inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
            hidden = ~scene.dynamic_mask[src] & scene.object_covers(uv, dst)
            flows.append((uv - grid).astype(np.float32))
            oks.append(inside & ~hidden)
    scene.flow_forward = np.stack(fwd) if fwd else np.zeros((0, h, w, 2), np.float32)
    scene.flow_backward = np.stack(bwd) if bwd else np.zeros((0, h, w, 2), np.float32)
    scene.flow_forward_valid = np.stack(fwd_ok) if fwd_ok else np.zeros((0, h, w), bool)
    scene.flow_backward_valid = np.stack(bwd_ok) if bwd_ok else np.zeros((0, h, w), bool)
    return scene
