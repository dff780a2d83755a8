"""The demo report: markdown + PNGs (metrics tables, depth / confidence previews, camera paths, 3D-flow overlays)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egomono4d.viewer import (
    confidence_preview,
    depth_preview,
    draw_tracks,
    grid,
    label,
    snapshot,
    trajectory_plot,
    write_png,
)


@dataclass
class ClipPictures:
    key: str
    files: dict[str, str] = field(default_factory=dict)


def clip_pictures(clip, gt_extrinsics: np.ndarray | None, directory: Path) -> ClipPictures:
    """Write the PNGs of one reconstructed clip (the stored `ClipResult`, with frames if available)."""
    from egomono4d.geometry import transform_points

    directory.mkdir(parents=True, exist_ok=True)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in clip.key)
    pictures = ClipPictures(clip.key)
    T = clip.num_frames
    shown = sorted({0, T // 2, T - 1})
    valid = clip.valid_mask()
    rows = []
    for t in shown:
        rgb = clip.frames[t] if clip.frames is not None else depth_preview(clip.depths[t], valid[t])
        tiles = [label(rgb, f"frame {t}"), label(depth_preview(clip.depths[t], valid[t]), "depth")]
        if clip.confidence is not None:
            tiles.append(label(confidence_preview(clip.confidence[t]), "confidence"))
        rows.extend(tiles)
    columns = 3 if clip.confidence is not None else 2
    write_png(directory / f"{safe}-previews.png", grid(rows, columns))
    pictures.files["previews"] = f"{safe}-previews.png"

    tracks_2d = clip.projected_tracks_2d()
    if tracks_2d is not None and clip.frames is not None:
        overlay = [label(draw_tracks(clip.frames[t], tracks_2d, clip.tracks_visible, upto=t, max_tracks=150),
                         f"3D-flow tracks up to frame {t}") for t in shown]  # fmt: skip
        write_png(directory / f"{safe}-flow3d.png", grid(overlay, len(overlay)))
        pictures.files["flow3d"] = f"{safe}-flow3d.png"

    paths = {}
    if gt_extrinsics is not None and T >= 3:
        import torch

        from egomono4d.metrics import camera_metrics

        fit = camera_metrics(clip.extrinsics, gt_extrinsics)
        aligned = transform_points(torch.as_tensor(fit.alignment), torch.as_tensor(clip.extrinsics[:, :3, 3])).numpy()
        paths = {"ground truth": gt_extrinsics[:, :3, 3], "reconstructed (Sim(3)-aligned)": aligned}
        unit = "m"  # aligned onto the ground truth's metric poses
    else:
        paths = {"reconstructed": clip.extrinsics[:, :3, 3]}
        unit = "m" if clip.metric else "units (up to scale)"
    write_png(directory / f"{safe}-trajectory.png",
              trajectory_plot(paths, size=(360, 480), title="camera path, top view", unit=unit))
    pictures.files["trajectory"] = f"{safe}-trajectory.png"
    write_png(directory / f"{safe}-snapshot.png", snapshot(clip, width=560))
    pictures.files["snapshot"] = f"{safe}-snapshot.png"
    return pictures


def write_markdown(path: Path, sections: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n\n".join(s.strip() for s in sections if s) + "\n")
    return path
