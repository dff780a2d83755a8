"""egomono4d.synthetic: procedural egocentric scenes (room, table, objects, moving bodies, head-mounted
camera) ray-cast with exact ground truth: depth, intrinsics, camera-to-world poses, dynamic masks,
occlusion-aware forward/backward flow and 2D/3D tracks. Entry point: `render_clip(SceneConfig(), seed)`;
`draw_scene_config(base, split, seed)` draws a clip's room, layout, K and motion (train / held-out ranges)."""

from egomono4d.synthetic.config import SceneConfig
from egomono4d.synthetic.render import SyntheticClip, render_clip
from egomono4d.synthetic.variation import HELDOUT_RANGES, TRAIN_RANGES, SceneRanges, draw_scene_config

__all__ = ["HELDOUT_RANGES", "TRAIN_RANGES", "SceneConfig", "SceneRanges", "SyntheticClip", "draw_scene_config",
           "render_clip"]
