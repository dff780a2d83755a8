"""Renderer parameters drawn per clip, from disjoint ranges for training and held-out clips.

`draw_scene_config(base, split, seed)`: a `SceneConfig` whose room size, table place (layout), camera
start, pitch, field of view (K) and head-motion scale are drawn for this clip (textures and object
placement come from the render seed as always). `split="train"` draws from `TRAIN_RANGES`,
`split="heldout"` from `HELDOUT_RANGES`: every held-out value lies in an interval no training clip
ever draws from, so a held-out score measures generalisation to unseen rooms, cameras and motion,
not recall of the training scenes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from egomono4d.synthetic.config import SceneConfig

__all__ = ["HELDOUT_RANGES", "TRAIN_RANGES", "SceneRanges", "draw_scene_config"]

Interval = tuple[float, float]


@dataclass(frozen=True)
class SceneRanges:
    """Intervals (low, high) of the per-clip draws; a tuple of intervals is a union (drawn uniformly
    among its members, then within one).

    room_width, room_depth, room_height: room size (metres, x, z, y); the room spans x in ±width/2,
        z from -depth/2 + 0.25 to depth/2 + 0.25.
    table_x, table_z: table offset from its default place (metres).
    camera_x: camera start x (metres; y = 1.5, z = 0.85 m in front of the table's default near edge
        plus the table's z offset).
    pitch_deg: mean head pitch (degrees); fov_deg: horizontal field of view (degrees), i.e. K;
    motion: `camera_motion` (head-motion scale).
    """

    room_width: tuple[Interval, ...]
    room_depth: tuple[Interval, ...]
    room_height: tuple[Interval, ...]
    table_x: tuple[Interval, ...]
    table_z: tuple[Interval, ...]
    camera_x: tuple[Interval, ...]
    pitch_deg: tuple[Interval, ...]
    fov_deg: tuple[Interval, ...]
    motion: tuple[Interval, ...]


TRAIN_RANGES = SceneRanges(
    room_width=((3.6, 4.4),), room_depth=((4.0, 4.8),), room_height=((2.4, 2.8),),
    table_x=((-0.15, 0.15),), table_z=((-0.1, 0.1),), camera_x=((-0.1, 0.1),),
    pitch_deg=((33.0, 41.0),), fov_deg=((62.0, 74.0),), motion=((0.6, 1.0),),
)  # fmt: skip
HELDOUT_RANGES = SceneRanges(
    room_width=((3.0, 3.4), (4.7, 5.2)), room_depth=((3.5, 3.8), (5.0, 5.5)), room_height=((2.9, 3.1),),
    table_x=((-0.35, -0.22), (0.22, 0.35)), table_z=((0.15, 0.25),), camera_x=((-0.25, -0.15), (0.15, 0.25)),
    pitch_deg=((27.0, 31.0), (43.0, 46.0)), fov_deg=((54.0, 59.0), (78.0, 84.0)), motion=((1.1, 1.4),),
)  # fmt: skip
RANGES = {"train": TRAIN_RANGES, "heldout": HELDOUT_RANGES}


def _draw(rng: np.random.Generator, union: tuple[Interval, ...]) -> float:
    low, high = union[int(rng.integers(len(union)))]
    return float(rng.uniform(low, high))


def draw_scene_config(base: SceneConfig, split: Literal["train", "heldout"], seed: int) -> SceneConfig:
    """`base` with this clip's room, layout, camera start, pitch, K (fov) and motion drawn from the
    split's ranges (deterministic in (split, seed); sizes, frames and fps are `base`'s)."""
    if split not in RANGES:
        raise ValueError(f"draw_scene_config: split={split!r} must be 'train' or 'heldout'")
    r = RANGES[split]
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5CE7E, 0 if split == "train" else 1])
    width, depth, height = _draw(rng, r.room_width), _draw(rng, r.room_depth), _draw(rng, r.room_height)
    table = (_draw(rng, r.table_x), _draw(rng, r.table_z))
    camera = (_draw(rng, r.camera_x), 1.5, -0.65 + table[1])
    return replace(
        base,
        room_low=(-width / 2, 0.0, -depth / 2 + 0.25), room_high=(width / 2, height, depth / 2 + 0.25),
        table_offset=table, camera_start=camera, camera_pitch_deg=_draw(rng, r.pitch_deg),
        horizontal_fov_deg=_draw(rng, r.fov_deg), camera_motion=_draw(rng, r.motion),
    )  # fmt: skip
