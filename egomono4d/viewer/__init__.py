"""Looking at results: a PNG snapshot with no viewer (`snapshot`), a Rerun `.rrd` export
(`export_rrd`, optional extra `viewer`), and the drawing helpers the demo report uses."""

from egomono4d.viewer.draw import (
    confidence_preview,
    depth_preview,
    draw_tracks,
    grid,
    label,
    trajectory_plot,
    write_png,
)
from egomono4d.viewer.rerun_export import ViewerExtraMissing, export_rrd, import_rerun
from egomono4d.viewer.snapshot import VirtualCamera, overview_camera, render_points, snapshot

__all__ = [
    "ViewerExtraMissing",
    "VirtualCamera",
    "confidence_preview",
    "depth_preview",
    "draw_tracks",
    "export_rrd",
    "grid",
    "import_rerun",
    "label",
    "overview_camera",
    "render_points",
    "snapshot",
    "trajectory_plot",
    "write_png",
]
