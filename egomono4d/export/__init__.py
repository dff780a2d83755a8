"""Exports of reconstructed clips to the formats other tools read.

COLMAP text models, per-frame / merged PLY point clouds, TUM trajectories, 16-bit
millimetre depth PNGs and 3D flow labels in General Flow's dataset layout. Input: the stored clip,
`egomono4d.io.ClipResult` (`load_clip` reads one with its RGB frames); pick a format with
`make_export_config(name, **options)` and run `get_exporter(cfg)(clip, directory)`.
"""

from egomono4d.export.colmap import ColmapModel, read_colmap_text, write_colmap_text
from egomono4d.export.depth_png import read_depth_png, write_depth_png
from egomono4d.export.exporters import (
    FORMATS,
    ColmapExportConfig,
    DepthPngExportConfig,
    GeneralFlowExportConfig,
    PlyExportConfig,
    TumExportConfig,
    get_exporter,
    make_export_config,
)
from egomono4d.export.loading import fit_frames, load_clip, with_frames
from egomono4d.export.ply import read_ply, write_ply
from egomono4d.export.rotation import quaternion_to_rotation, rotation_to_quaternion
from egomono4d.export.tum import read_tum, write_tum

__all__ = [
    "FORMATS",
    "ColmapExportConfig",
    "ColmapModel",
    "DepthPngExportConfig",
    "GeneralFlowExportConfig",
    "PlyExportConfig",
    "TumExportConfig",
    "fit_frames",
    "get_exporter",
    "load_clip",
    "make_export_config",
    "quaternion_to_rotation",
    "read_colmap_text",
    "read_depth_png",
    "read_ply",
    "read_tum",
    "rotation_to_quaternion",
    "with_frames",
    "write_colmap_text",
    "write_depth_png",
    "write_ply",
    "write_tum",
]
