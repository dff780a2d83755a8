"""The procedural scene: a room (box seen from inside), a table with objects, moving bodies, a head path.

World frame: metres, y up, floor at y = 0. Every primitive lives in its own local frame and
has a local-to-world rigid pose per frame (constant for static primitives), so textures
evaluated in local coordinates move with the surface. Camera poses are camera-to-world in
the OpenCV camera convention (x right, y down, z forward).

Randomness comes from independent streams (`_rng(seed, stream, index)`), so e.g. changing
the number of moving bodies leaves the room, the objects and the camera path unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from egomono4d.synthetic.config import SceneConfig

# The defaults of SceneConfig's layout (room_low/high, camera_start, camera_pitch_deg; table_offset 0).
ROOM_LOW = np.array(SceneConfig.room_low)
ROOM_HIGH = np.array(SceneConfig.room_high)
TABLE_TOP_Y = 0.75
TABLE_LOW = np.array([-0.65, TABLE_TOP_Y - 0.04, 0.15])
TABLE_HIGH = np.array([0.65, TABLE_TOP_Y, 1.05])
CAMERA_START = np.array(SceneConfig.camera_start)
CAMERA_PITCH_DEG = SceneConfig.camera_pitch_deg
DRIFT_PERIOD_S = 24.0
MAX_DRIFT_M = 1.0

_STREAM_TEXTURE, _STREAM_OBJECTS, _STREAM_CAMERA, _STREAM_BODIES, _STREAM_NOISE = range(5)


def _rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, stream, index])


@dataclass
class Texture:
    """Band-limited procedural texture: a sum of 3D sinusoids in the primitive's local frame.

    frequencies: (K, 3) rad/m; phases (K,); amplitudes (K,); channel_mix (K, 3) how each
    sinusoid tints R, G, B; base (3,) mean colour in [0, 1].
    """

    frequencies: np.ndarray
    phases: np.ndarray
    amplitudes: np.ndarray
    channel_mix: np.ndarray
    base: np.ndarray


@dataclass
class Primitive:
    """One shape. kind: 'room' (inside of a box), 'box' or 'sphere'; size: half extents (3,) or radius.

    body: -1 for static primitives, else the moving body index (poses in `Scene.body_poses`).
    pose: (4, 4) local-to-world of a static primitive (ignored for bodies).
    """

    kind: Literal["room", "box", "sphere"]
    size: np.ndarray
    body: int
    pose: np.ndarray
    texture: Texture


@dataclass
class Scene:
    """primitives; body_poses (K, T, 4, 4) local-to-world of the moving bodies per frame;
    camera_poses (T, 4, 4) camera-to-world; intrinsics (3, 3) pixels (centres at +0.5)."""

    primitives: list[Primitive]
    body_poses: np.ndarray
    camera_poses: np.ndarray
    intrinsics: np.ndarray

    def primitive_pose(self, index: int, frame: int) -> np.ndarray:
        """(4, 4) local-to-world pose of primitive `index` at `frame`."""
        prim = self.primitives[index]
        return prim.pose if prim.body < 0 else self.body_poses[prim.body, frame]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def _texture(rng: np.random.Generator, base: np.ndarray | None = None, num_waves: int = 16) -> Texture:
    # wavelengths log-uniform in [1.5 cm, 60 cm]; amplitude ~ wavelength^0.5 (pinkish spectrum)
    wavelengths = np.exp(rng.uniform(np.log(0.015), np.log(0.6), size=num_waves))
    directions = rng.normal(size=(num_waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    amplitudes = np.sqrt(wavelengths / 0.6)
    amplitudes /= np.sqrt((amplitudes**2).sum() / 2.0)  # unit variance of the sum
    if base is None:
        base = rng.uniform(0.25, 0.8, size=3)
    return Texture(
        frequencies=directions * (2.0 * np.pi / wavelengths)[:, None],
        phases=rng.uniform(0.0, 2.0 * np.pi, size=num_waves),
        amplitudes=amplitudes,
        channel_mix=rng.uniform(0.5, 1.0, size=(num_waves, 3)) * rng.choice([-1.0, 1.0], size=(num_waves, 1)),
        base=np.asarray(base, dtype=np.float64),
    )


def _table_box(config: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the table top (world metres), shifted by `config.table_offset`."""
    shift = np.array([config.table_offset[0], 0.0, config.table_offset[1]])
    return TABLE_LOW + shift, TABLE_HIGH + shift


def _static_primitives(config: SceneConfig, seed: int) -> list[Primitive]:
    tex = _rng(seed, _STREAM_TEXTURE)
    room_low, room_high = np.array(config.room_low, np.float64), np.array(config.room_high, np.float64)
    table_low, table_high = _table_box(config)
    prims = [
        Primitive(
            kind="room",
            size=(room_high - room_low) / 2,
            body=-1,
            pose=_pose(np.eye(3), (room_high + room_low) / 2),
            texture=_texture(tex, base=tex.uniform(0.45, 0.75, size=3)),
        ),
        Primitive(
            kind="box",
            size=(table_high - table_low) / 2,
            body=-1,
            pose=_pose(np.eye(3), (table_high + table_low) / 2),
            texture=_texture(tex, base=np.array([0.55, 0.38, 0.22]) + tex.uniform(-0.08, 0.08, size=3)),
        ),
    ]
    leg_half = np.array([0.03, (table_low[1]) / 2, 0.03])
    for lx in (table_low[0] + 0.06, table_high[0] - 0.06):
        for lz in (table_low[2] + 0.06, table_high[2] - 0.06):
            prims.append(
                Primitive(
                    kind="box",
                    size=leg_half,
                    body=-1,
                    pose=_pose(np.eye(3), np.array([lx, leg_half[1], lz])),
                    texture=_texture(tex, base=np.array([0.35, 0.25, 0.15])),
                )
            )
    objects = _rng(seed, _STREAM_OBJECTS)
    for _ in range(config.num_static_objects):
        x = objects.uniform(table_low[0] + 0.1, table_high[0] - 0.1)
        z = objects.uniform(table_low[2] + 0.1, table_high[2] - 0.1)
        if objects.uniform() < 0.5:
            half = objects.uniform(0.03, 0.09, size=3)
            rot = _rotation(np.array([0.0, 1.0, 0.0]), objects.uniform(0, np.pi))
            prims.append(
                Primitive(
                    "box", half, -1, _pose(rot, np.array([x, TABLE_TOP_Y + half[1], z])), _texture(objects)
                )
            )
        else:
            radius = objects.uniform(0.03, 0.08)
            prims.append(
                Primitive(
                    "sphere",
                    np.array([radius]),
                    -1,
                    _pose(np.eye(3), np.array([x, TABLE_TOP_Y + radius, z])),
                    _texture(objects),
                )
            )
    return prims


def _moving_bodies(config: SceneConfig, seed: int, times: np.ndarray) -> tuple[list[Primitive], np.ndarray]:
    """Rigid bodies above the table: smooth Lissajous translation + constant-rate spin."""
    prims: list[Primitive] = []
    poses = np.zeros((config.num_moving_bodies, len(times), 4, 4))
    shift = np.array([config.table_offset[0], 0.0, config.table_offset[1]])  # the bodies stay above the table
    for k in range(config.num_moving_bodies):
        rng = _rng(seed, _STREAM_BODIES, k)
        size = config.body_size * rng.uniform(0.8, 1.25)
        if k % 2 == 0:  # "hand": a sphere
            prim = Primitive("sphere", np.array([size]), k, np.eye(4), _texture(rng))
        else:  # "held object": an elongated box
            half = size * np.array([1.0, rng.uniform(0.5, 0.9), rng.uniform(1.2, 1.8)])
            prim = Primitive("box", half, k, np.eye(4), _texture(rng))
        prims.append(prim)
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.92, 1.1), rng.uniform(0.3, 0.7)]) + shift
        amplitude = rng.uniform(0.06, 0.16, size=3)
        frequency = rng.uniform(0.3, 0.8, size=3)  # Hz
        phase = rng.uniform(0, 2 * np.pi, size=3)
        axis = rng.normal(size=3)
        spin = np.deg2rad(rng.uniform(40.0, 110.0)) * rng.choice([-1.0, 1.0])  # rad/s
        start = _rotation(rng.normal(size=3), rng.uniform(0, np.pi))
        for i, t in enumerate(times):
            position = centre + amplitude * np.sin(2 * np.pi * frequency * t + phase)
            poses[k, i] = _pose(_rotation(axis, spin * t) @ start, position)
    return prims, poses


def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) camera-to-world rotation (OpenCV camera) looking along yaw (about +y, 0 = +z) and
    pitch (radians, positive looks down), rolled about the optical axis."""
    forward = np.array([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, forward], axis=1)


def _smooth_noise(
    rng: np.random.Generator, times: np.ndarray, freqs: tuple[float, float], n: int = 4
) -> np.ndarray:
    """A smooth random signal of unit-ish amplitude: sum of n sinusoids with random Hz in `freqs`."""
    f = rng.uniform(*freqs, size=n)
    p = rng.uniform(0, 2 * np.pi, size=n)
    a = rng.uniform(0.5, 1.0, size=n)
    return (a[None] * np.sin(2 * np.pi * f[None] * times[:, None] + p[None])).sum(1) / a.sum()


def _camera_path(config: SceneConfig, seed: int, times: np.ndarray) -> np.ndarray:
    """(T, 4, 4) camera-to-world from `config.camera_start`: with camera_path "drift", a forward drift
    ~0.15 m/s (a slow back-and-forth of period DRIFT_PERIOD_S or shorter, at most ±MAX_DRIFT_M from the
    start, so that clips of any length stay inside the room); with "loop", a horizontal circle of
    `loop_radius` m per `loop_period_s` s (the place is revisited every period); then head yaw ±12°,
    pitch ±6° about `camera_pitch_deg`, roll ±3°, plus small fast jitter (±4 mm, ±0.6°), all scaled by
    `camera_motion`. The head noise is not periodic: a revisit never repeats a frame."""
    rng = _rng(seed, _STREAM_CAMERA)
    m = config.camera_motion
    drift_dir = np.array([rng.uniform(-0.4, 0.4), 0.0, 1.0])
    speed = m * 0.15
    omega = max(2.0 * np.pi / DRIFT_PERIOD_S, speed / MAX_DRIFT_M)
    drift = speed * (np.sin(omega * times) / omega)[:, None] * drift_dir[None]
    if config.camera_path == "loop":
        angle = 2.0 * np.pi * times / config.loop_period_s
        drift = m * config.loop_radius * np.stack([np.sin(angle), np.zeros_like(angle), 1.0 - np.cos(angle)], axis=1)
    bob = m * 0.02 * _smooth_noise(rng, times, (0.8, 1.6))
    jitter = m * 0.004 * np.stack([_smooth_noise(rng, times, (3.0, 6.0)) for _ in range(3)], axis=1)
    yaw = m * np.deg2rad(12.0) * _smooth_noise(rng, times, (0.15, 0.4))
    pitch = np.deg2rad(config.camera_pitch_deg) + m * np.deg2rad(6.0) * _smooth_noise(rng, times, (0.2, 0.5))
    roll = m * np.deg2rad(3.0) * _smooth_noise(rng, times, (0.2, 0.6))
    rot_jitter = (
        m * np.deg2rad(0.6) * np.stack([_smooth_noise(rng, times, (3.0, 6.0)) for _ in range(3)], axis=1)
    )
    poses = np.zeros((len(times), 4, 4))
    for i in range(len(times)):
        position = np.array(config.camera_start, np.float64) + drift[i] + jitter[i] + np.array([0.0, bob[i], 0.0])
        rotation = look_rotation(
            yaw[i] + rot_jitter[i, 0], pitch[i] + rot_jitter[i, 1], roll[i] + rot_jitter[i, 2]
        )
        poses[i] = _pose(rotation, position)
    return poses


def pinhole_intrinsics(config: SceneConfig) -> np.ndarray:
    """(3, 3) pixel intrinsics, fx = fy from the horizontal FOV, principal point at the image centre."""
    f = (config.width / 2.0) / np.tan(np.deg2rad(config.horizontal_fov_deg) / 2.0)
    return np.array([[f, 0.0, config.width / 2.0], [0.0, f, config.height / 2.0], [0.0, 0.0, 1.0]])


def build_scene(config: SceneConfig, seed: int) -> Scene:
    """The deterministic scene of (config, seed)."""
    times = np.arange(config.num_frames, dtype=np.float64) / config.fps
    static = _static_primitives(config, seed)
    bodies, body_poses = _moving_bodies(config, seed, times)
    return Scene(
        primitives=static + bodies,
        body_poses=body_poses,
        camera_poses=_camera_path(config, seed, times),
        intrinsics=pinhole_intrinsics(config),
    )


def noise_rng(seed: int) -> np.random.Generator:
    """The stream for image noise."""
    return _rng(seed, _STREAM_NOISE)
