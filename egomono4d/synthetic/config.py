"""`SceneConfig`: every control of a synthetic egocentric clip (sizes in pixels, motion in metres/seconds)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from egomono4d.correspondence.tracks import DEFAULT_TRACK_GRID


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
    room_low, room_high: the room's box corners (world metres, y up, floor at y = 0: room_low[1] = 0).
    table_offset:        (x, z) shift of the table (metres) from its default place (top 1.3 × 0.9 m at 0.75 m
                         height, x in [-0.65, 0.65], z in [0.15, 1.05]).
    camera_start:        the head's start position (world metres).
    camera_pitch_deg:    mean downward pitch of the head (degrees).
    camera_path:         "drift": a slow back-and-forth drift (period 24 s or shorter), head yaw/pitch/roll
                         noise; "loop": the head circles a horizontal loop of `loop_radius` metres around
                         `camera_start` once per `loop_period_s` (revisits every period) with the same
                         non-periodic head noise, so a revisit sees the place again but never the same frame.
    loop_radius:         radius of the loop path (metres).
    loop_period_s:       seconds per loop.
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
    track_grid: int = DEFAULT_TRACK_GRID
    query_frame: int = 0
    room_low: tuple[float, float, float] = (-2.0, 0.0, -2.0)
    room_high: tuple[float, float, float] = (2.0, 2.6, 2.5)
    table_offset: tuple[float, float] = (0.0, 0.0)
    camera_start: tuple[float, float, float] = (0.0, 1.5, -0.65)
    camera_pitch_deg: float = 38.0
    camera_path: Literal["drift", "loop"] = "drift"
    loop_radius: float = 0.15
    loop_period_s: float = 4.0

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

        low, high = tuple(self.room_low), tuple(self.room_high)
        need(len(low) == 3 and low[1] == 0.0, "room_low", "must be (x, 0, z): the floor is at y = 0")
        need(len(high) == 3 and all(h - lo >= 1.5 for lo, h in zip(low, high)) and high[1] >= 2.0, "room_high",
             "must exceed room_low by >= 1.5 m per axis, with a ceiling >= 2 m")
        tx, tz = self.table_offset
        need(low[0] + 0.9 <= tx <= high[0] - 0.9 and low[2] + 0.4 <= tz + 0.15 and tz + 1.05 <= high[2] - 0.25,
             "table_offset",
             "must keep the table (1.3 × 0.9 m) at least 0.25 m from the walls")
        need(len(self.camera_start) == 3 and all(lo + 0.5 <= c <= h - 0.5 for lo, c, h in
                                                 zip(low, self.camera_start, high)),
             "camera_start", "must be inside the room, at least 0.5 m from every wall, floor and ceiling")
        need(0.0 <= self.camera_pitch_deg <= 80.0, "camera_pitch_deg", "must be in [0, 80] degrees")
        need(self.camera_path in ("drift", "loop"), "camera_path", "must be 'drift' or 'loop'")
        need(0.0 < self.loop_radius <= 0.5, "loop_radius", "must be in (0, 0.5] metres")
        need(self.loop_period_s > 0.0, "loop_period_s", "must be > 0 seconds")

    @property
    def query_frame_index(self) -> int:
        """`query_frame` as a non-negative frame index."""
        return self.query_frame % self.num_frames
