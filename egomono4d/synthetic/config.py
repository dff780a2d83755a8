"""`SceneConfig`: every control of a synthetic egocentric clip (sizes in pixels, motion in metres/seconds)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class SceneConfig:
    """Controls of `render_clip`.

    num_frames:          T, frames in the clip (>= 2).
    height, width:       image size in pixels (any size >= 8).
    fps:                 frame rate; motion is specified per second, so a higher fps means
                         smaller per-frame motion.
    horizontal_fov_deg:  horizontal field of view of the pinhole camera (fx = fy).
    camera_motion:       scale of the head motion (forward drift, head rotation and jitter);
                         0 gives a static camera, 1 a typical head-mounted camera.
    num_moving_bodies:   rigid bodies (hands / held objects) moving in the world (>= 0).
    body_size:           scale of the moving bodies in metres (sphere radius / box half size);
                         the main control of the dynamic fraction of the image.
    num_static_objects:  boxes and spheres standing on the table.
    image_noise:         std of additive Gaussian noise on the 8-bit RGB values (0 = none).
    track_grid:          tracks are queried on a `track_grid × track_grid` grid of pixel centres.
    query_frame:         frame the track queries are taken on (negative counts from the end).
    """

    name: Literal["egocentric_room"] = "egocentric_room"
    num_frames: int = 40
    height: int = 288
    width: int = 384
    fps: float = 30.0
    horizontal_fov_deg: float = 70.0
    camera_motion: float = 1.0
    num_moving_bodies: int = 2
    body_size: float = 0.08
    num_static_objects: int = 4
    image_noise: float = 0.0
    track_grid: int = 35
    query_frame: int = 0

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, problem: str) -> None:
            if not ok:
                raise ValueError(f"SceneConfig.{field}={getattr(self, field)!r}: {problem}")

        need(isinstance(self.num_frames, int) and self.num_frames >= 2, "num_frames", "must be an int >= 2")
        need(isinstance(self.height, int) and self.height >= 8, "height", "must be an int >= 8")
        need(isinstance(self.width, int) and self.width >= 8, "width", "must be an int >= 8")
        need(self.fps > 0, "fps", "must be > 0")
        need(10.0 <= self.horizontal_fov_deg <= 150.0, "horizontal_fov_deg", "must be in [10, 150] degrees")
        need(0.0 <= self.camera_motion <= 5.0, "camera_motion", "must be in [0, 5]")
        need(
            isinstance(self.num_moving_bodies, int) and 0 <= self.num_moving_bodies <= 16,
            "num_moving_bodies",
            "must be an int in [0, 16]",
        )
        need(0.0 < self.body_size <= 0.3, "body_size", "must be in (0, 0.3] metres")
        need(
            isinstance(self.num_static_objects, int) and 0 <= self.num_static_objects <= 16,
            "num_static_objects",
            "must be an int in [0, 16]",
        )
        need(self.image_noise >= 0.0, "image_noise", "must be >= 0")
        need(isinstance(self.track_grid, int) and self.track_grid >= 1, "track_grid", "must be an int >= 1")
        need(
            isinstance(self.query_frame, int) and -self.num_frames <= self.query_frame < self.num_frames,
            "query_frame",
            f"must index one of the {self.num_frames} frames",
        )

    @property
    def query_frame_index(self) -> int:
        """`query_frame` as a non-negative frame index."""
        return self.query_frame % self.num_frames
