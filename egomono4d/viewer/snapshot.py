"""A static 4D snapshot of one clip as a PNG, with no viewer installed.

The clip's world points (every frame, subsampled) are rendered from a virtual camera behind
and above the recorded path by projection with a z-buffer; the camera path, frustums of a
few frames and the 3D-flow trajectories are drawn on top. Next to it: the first frame with
its 2D tracks, a depth and a confidence preview and a top view of the path.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from egomono4d.io.clip_result import ClipResult
from egomono4d.viewer.draw import (
    FLYING_COLOR,
    PALETTE,
    color_bar,
    colorize,
    confidence_preview,
    depth_preview,
    depth_range,
    draw_tracks,
    grid,
    label,
    legend_swatch,
    trajectory_plot,
)


@dataclass
class VirtualCamera:
    """A pinhole camera for rendering: world-to-camera (4, 4), pixel K (3, 3), size."""

    world_to_camera: np.ndarray
    K: np.ndarray
    height: int
    width: int

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world → ((N, 2) pixel coords, (N,) z); z ≤ 0 is behind the camera."""
        cam = points @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        z = cam[:, 2]
        uv = cam[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
        return uv * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]], z


def overview_camera(clip: ClipResult, points: np.ndarray, height: int, width: int) -> VirtualCamera:
    """A camera behind and above the recorded path, looking at the points' centre, all in view."""
    centres = clip.extrinsics[:, :3, 3]
    forward = clip.extrinsics[:, :3, 2].mean(0)
    down = clip.extrinsics[:, :3, 1].mean(0)
    forward /= max(np.linalg.norm(forward), 1e-9)
    down -= forward * (down @ forward)
    down /= max(np.linalg.norm(down), 1e-9)
    target = np.median(points, axis=0) if len(points) else centres.mean(0) + forward
    spread = np.percentile(np.linalg.norm(points - target, axis=1), 90) if len(points) else 1.0
    extent = max(spread, np.linalg.norm(centres - target, axis=1).max(), 1e-6)
    eye = target - forward * 2.2 * extent - down * 1.2 * extent
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= max(np.linalg.norm(x), 1e-9)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])  # rows: camera axes in world coordinates
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3] = rotation
    world_to_camera[:3, 3] = -rotation @ eye
    focal = 0.5 * width / np.tan(np.radians(30))
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    return VirtualCamera(world_to_camera, K, height, width)


def render_points(camera: VirtualCamera, points: np.ndarray, colors: np.ndarray, splat: int = 2) -> np.ndarray:
    """Z-buffered render of (N, 3) world points with (N, 3) uint8 colours → (H, W, 3) uint8 (white background)."""
    image = np.full((camera.height, camera.width, 3), 255, np.uint8)
    uv, z = camera.project(points)
    cols = np.floor(uv[:, 0]).astype(np.int64)
    rows = np.floor(uv[:, 1]).astype(np.int64)
    inside = (z > 1e-6) & (cols >= 0) & (cols < camera.width) & (rows >= 0) & (rows < camera.height)
    cols, rows, z, colors = cols[inside], rows[inside], z[inside], colors[inside]
    order = np.argsort(-z, kind="stable")  # far first: near points overwrite
    for dr in range(splat):
        for dc in range(splat):
            r = np.clip(rows[order] + dr, 0, camera.height - 1)
            c = np.clip(cols[order] + dc, 0, camera.width - 1)
            image[r, c] = colors[order]
    return image


def draw_polyline(image: np.ndarray, camera: VirtualCamera, points: np.ndarray, color, thickness: int = 1) -> None:
    uv, z = camera.project(np.asarray(points, np.float64).reshape(-1, 3))
    for a in range(len(uv) - 1):
        if z[a] > 1e-6 and z[a + 1] > 1e-6 and np.isfinite(uv[a : a + 2]).all() and np.abs(uv[a : a + 2]).max() < 1e5:
            p0 = tuple(int(v) for v in np.round(uv[a]))
            p1 = tuple(int(v) for v in np.round(uv[a + 1]))
            cv2.line(image, p0, p1, color, thickness, cv2.LINE_AA)


def frustum_lines(clip: ClipResult, frame: int, depth: float) -> list[np.ndarray]:
    """World-space line strips of a camera frustum at distance `depth` (for drawing)."""
    K_inv = np.linalg.inv(clip.intrinsics[frame])
    corners_px = np.array([[0, 0, 1], [clip.width, 0, 1], [clip.width, clip.height, 1], [0, clip.height, 1]], float)
    corners = (corners_px @ K_inv.T) * depth
    pose = clip.extrinsics[frame]
    world = corners @ pose[:3, :3].T + pose[:3, 3]
    centre = pose[:3, 3]
    return [np.stack([centre, c]) for c in world] + [np.concatenate([world, world[:1]])]


def default_frame(clip: ClipResult) -> int:
    """The frame the 2D panels show by default: 1 when frame 0 has no confidence (no previous frame to pair
    with), so every panel shows the same frame; else 0."""
    return 1 if clip.confidence is not None and clip.num_frames > 1 else 0


def depth_panel(clip: ClipResult, frame: int, panel_hw: tuple[int, int], unit: str) -> np.ndarray:
    """The depth of `frame` (turbo, near blue → far red) with flying pixels in magenta, a colour bar in
    `unit` and the flying-pixel legend below it."""
    depth, valid = clip.depths[frame], clip.valid_mask()[frame]
    positive = np.isfinite(depth) & (depth > 0)
    lo, hi = depth_range(depth, valid)
    image = colorize(depth, positive, lo=lo, hi=hi)
    flying = clip.flying[frame] if clip.flying is not None else np.zeros(depth.shape, bool)
    image[flying & positive] = FLYING_COLOR
    image = cv2.resize(image, panel_hw[::-1], interpolation=cv2.INTER_NEAREST)
    image = label(image, f"depth (frame {frame})")
    bar = color_bar(panel_hw[1], lo, hi, unit)
    share = 100.0 * float((flying & positive).sum()) / max(1, int(positive.sum()))
    text = f"flying pixels ({share:.1f}%)" if clip.flying is not None else "flying pixels: not in this output"
    legend = legend_swatch(panel_hw[1], FLYING_COLOR, text + ", black = no depth")
    return np.concatenate([image, bar, legend], axis=0)


def confidence_panel(clip: ClipResult, frame: int, panel_hw: tuple[int, int]) -> np.ndarray:
    """The confidence of `frame` on [0, 1]; frame 0 has none (its pair (t-1, t) does not exist): a grey panel
    that says so, never another frame's confidence under this frame's label."""
    if frame == 0 and clip.num_frames > 1:
        image = np.full((*panel_hw, 3), 200, np.uint8)
        return np.concatenate([label(image, "confidence (frame 0: none, no previous frame)"),
                               color_bar(panel_hw[1], 0.0, 1.0, "", colormap=cv2.COLORMAP_VIRIDIS)], axis=0)
    image = cv2.resize(confidence_preview(clip.confidence[frame]), panel_hw[::-1], interpolation=cv2.INTER_NEAREST)
    return np.concatenate([label(image, f"confidence (frame {frame})"),
                           color_bar(panel_hw[1], 0.0, 1.0, "", colormap=cv2.COLORMAP_VIRIDIS)], axis=0)


def snapshot(clip: ClipResult, *, width: int = 640, max_points: int = 150_000,
             frame: int | None = None) -> np.ndarray:
    """The clip's 4D snapshot as one (H, W, 3) uint8 RGB image; the 2D panels (frame + tracks, depth with its
    colour bar and flying-pixel legend, confidence) all show `frame` (default `default_frame`)."""
    frame = default_frame(clip) if frame is None else frame
    height = int(width * 0.75)
    points, valid = clip.world_point_cloud(), clip.valid_mask()
    colors = clip.frames if clip.frames is not None else np.stack([depth_preview(d, v) for d, v in zip(clip.depths, valid)])
    flat_points, flat_colors = points[valid], colors[valid]
    if len(flat_points) > max_points:
        pick = np.linspace(0, len(flat_points) - 1, max_points).astype(np.int64)
        flat_points, flat_colors = flat_points[pick], flat_colors[pick]
    camera = overview_camera(clip, flat_points, height, width)
    scene = render_points(camera, flat_points.astype(np.float64), flat_colors)
    scale = float(np.median(clip.depths[valid])) if valid.any() else 1.0
    draw_polyline(scene, camera, clip.extrinsics[:, :3, 3], (0, 0, 0), 2)
    for f in sorted({0, clip.num_frames // 2, clip.num_frames - 1}):
        for strip in frustum_lines(clip, f, 0.15 * scale):
            draw_polyline(scene, camera, strip, (220, 20, 60), 1)
    if clip.tracks_3d is not None:
        n = clip.tracks_3d.shape[1]
        for k, index in enumerate(np.linspace(0, n - 1, min(n, 100)).astype(int) if n else []):
            vis = clip.tracks_visible[:, index]
            if vis.sum() >= 2:
                draw_polyline(scene, camera, clip.tracks_3d[vis, index], PALETTE[k % len(PALETTE)], 1)
    scene = label(scene, f"{clip.key}: {clip.num_frames} frames, points + camera path + 3D tracks")
    frame = int(np.clip(frame, 0, clip.num_frames - 1))
    rgb = clip.frames[frame] if clip.frames is not None else depth_preview(clip.depths[frame], valid[frame])
    tracks_2d = clip.projected_tracks_2d()
    if tracks_2d is not None:
        rgb = draw_tracks(rgb, tracks_2d, clip.tracks_visible)
    panel_hw = (round(384 * clip.height / clip.width), 384)
    big = lambda image: cv2.resize(image, panel_hw[::-1], interpolation=cv2.INTER_NEAREST)
    unit = "m" if clip.metric else "units (up to scale)"
    panels = [label(big(rgb), f"frame {frame} + 2D tracks"), depth_panel(clip, frame, panel_hw, unit)]
    if clip.confidence is not None:
        panels.append(confidence_panel(clip, frame, panel_hw))
    panels.append(trajectory_plot({"camera": clip.extrinsics[:, :3, 3]}, size=panel_hw, title="top view", unit=unit))
    tall = max(p.shape[0] for p in panels)  # legends under some panels: pad the others (white), never squash
    panels = [np.pad(p, ((0, tall - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in panels]
    side = grid(panels, columns=2)
    side = cv2.resize(side, (int(side.shape[1] * height / side.shape[0]), height), interpolation=cv2.INTER_AREA)
    return np.concatenate([scene, side], axis=1)
