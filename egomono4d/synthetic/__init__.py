"""egomono4d.synthetic: procedural egocentric scenes (room, table, objects, moving bodies, head-mounted
camera) ray-cast with exact ground truth: depth, intrinsics, camera-to-world poses, dynamic masks,
occlusion-aware forward/backward flow and 2D/3D tracks. Entry point: `render_clip(SceneConfig(), seed)`."""

from egomono4d.synthetic.config import SceneConfig
from egomono4d.synthetic.render import SyntheticClip, render_clip

__all__ = ["SceneConfig", "SyntheticClip", "render_clip"]
