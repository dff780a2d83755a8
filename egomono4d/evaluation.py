"""Evaluation of reconstruct outputs against ground truth: the paper's four tables, per dataset (no Ray).

For each clip present in both the outputs (`egomono4d.io.open_output`) and the ground-truth
shards (`{key}.gt.npz`: camera-to-world extrinsics, z-depth in metres, pixel intrinsics):
- point clouds (`egomono4d.metrics.pointcloud_metrics`): predicted world points (output depth,
  K, poses) vs GT world points (GT depth, K, poses) pixel by pixel, one Sim(3) per clip,
  per-frame Chamfer (plain, mm) and F-score at 1 / 2.5 / 5 cm;
- 3D flow (`flow3d_metrics`): the output's 3D tracks vs the same 2D tracks (the tracks projected
  into the output's cameras) lifted with the GT point maps; Sim(3) on frame 0's point clouds;
  ADE / FDE (mm), P_5 / P_10 (%); tracks visible in all frames only;
- cameras (`camera_metrics`): ATE, RPE-T (mm), RPE-R (deg), Δ = 1, after Sim(3) on positions;
- video depth (`video_depth_metrics`): one least-squares scale + shift per clip, AbsRel, δ.
Pixels flagged flying in the output and pixels without GT depth are excluded.
A clip without ground truth (or without the part a table needs) is reported, never fatal.
When the GT resolution differs from the output's, GT depth and K are brought to the output
resolution by scale-to-cover + centre crop (the service's `crop` resize).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from egomono4d.io.clip import GroundTruth

TABLES = ("pointcloud", "flow3d", "camera", "depth")


@dataclass(frozen=True)
class EvaluationConfig:
    """Which tables and their thresholds (metres for distances; δ ratios > 1 for depth)."""

    pointcloud: bool = True
    flow3d: bool = True
    camera: bool = True
    depth: bool = True
    f_thresholds_m: tuple[float, ...] = (0.01, 0.025, 0.05)
    max_points: int = 20000
    flow_thresholds_m: tuple[float, ...] = (0.05, 0.10)
    camera_statistic: str = "mean"
    depth_deltas: tuple[float, ...] = (1.025, 1.05, 1.1, 1.25)

    def __post_init__(self) -> None:
        if self.camera_statistic not in ("mean", "rmse"):
            raise ValueError(f"camera_statistic must be 'mean' or 'rmse', got {self.camera_statistic!r}")


@dataclass
class ClipEvaluation:
    """One clip's values (column name → number, per table) and what could not be computed, with why."""

    dataset: str
    key: str
    values: dict[str, dict[str, float]] = field(default_factory=dict)
    missing: dict[str, str] = field(default_factory=dict)


@dataclass
class EvaluationResult:
    """Per-clip evaluations and, per table, one row per dataset (means over that dataset's clips)."""

    clips: list[ClipEvaluation]
    tables: dict[str, list[dict]]
    problems: list[str]


# ----------------------------------------------------------------------------- per clip


def world_points_from_depth(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> torch.Tensor:
    """(T, H, W) z-depth, (T, 3, 3) pixel K, (T, 4, 4) camera-to-world → (T, H, W, 3) float64 world points."""
    from egomono4d.geometry import transform_points, unproject

    as64 = lambda a: torch.from_numpy(np.array(a, dtype=np.float64))  # a writable float64 copy
    cam = unproject(as64(depth), as64(K), normalized=False)
    t, h, w, _ = cam.shape
    return transform_points(as64(c2w), cam.reshape(t, h * w, 3)).reshape(t, h, w, 3)


def fit_ground_truth(gt: GroundTruth, height: int, width: int) -> GroundTruth:
    """GT depth / K at the output resolution (scale to cover, centre crop; depth nearest-neighbour)."""
    if gt.depth is None or gt.depth.shape[1:] == (height, width):
        return gt
    from egomono4d.io.preprocess import Preprocessing

    h, w = gt.depth.shape[1:]
    pre = Preprocessing.to_resolution((h, w), (height, width), "crop")
    depth = np.stack([pre.depth(d) for d in gt.depth])
    K = None if gt.intrinsics is None else pre.intrinsics(gt.intrinsics, (h, w))
    return GroundTruth(extrinsics=gt.extrinsics, depth=depth.astype(np.float32), intrinsics=K)


def evaluate_clip(pred, gt: GroundTruth, config: EvaluationConfig = EvaluationConfig(), dataset: str = "") -> ClipEvaluation:
    """All tables for one clip. `pred`: the stored clip, an `egomono4d.io.ClipResult` (depths, intrinsics, extrinsics, flying, tracks)."""
    from egomono4d.metrics import (
        camera_metrics,
        flow3d_metrics,
        pointcloud_metrics,
        sample_tracks,
        video_depth_metrics,
    )

    out = ClipEvaluation(dataset=dataset, key=pred.key)
    T, H, W = pred.depths.shape
    gt = fit_ground_truth(gt, H, W)
    for name, array, shape in (("extrinsics", gt.extrinsics, (T, 4, 4)), ("depth", gt.depth, (T, H, W))):
        if array is not None and array.shape != shape:
            out.missing.update(dict.fromkeys(TABLES, f"ground-truth {name} has shape {array.shape}, outputs need {shape}"))
            return out
    gt_K = None if gt.intrinsics is None else np.broadcast_to(np.asarray(gt.intrinsics, np.float64), (T, 3, 3))
    not_flying = ~pred.flying if pred.flying is not None else np.ones((T, H, W), bool)
    have_points = gt.depth is not None and gt.extrinsics is not None and gt_K is not None
    need = "ground-truth depth, intrinsics and poses"

    def attempt(table: str, enabled: bool, available: bool, why: str, compute) -> None:
        if not enabled:
            return
        if not available:
            out.missing[table] = f"no {why}"
            return
        try:
            out.values[table] = compute()
        except ValueError as error:
            out.missing[table] = str(error)

    def pointcloud():
        pred_pts = world_points_from_depth(pred.depths, pred.intrinsics, pred.extrinsics).reshape(T, H * W, 3)
        gt_pts = world_points_from_depth(gt.depth, gt_K, gt.extrinsics).reshape(T, H * W, 3)
        valid = (not_flying & (gt.depth > 0) & np.isfinite(gt.depth)).reshape(T, H * W)
        pick = np.unique(np.linspace(0, H * W - 1, min(H * W, config.max_points)).astype(np.int64))
        m = pointcloud_metrics(pred_pts[:, pick], gt_pts[:, pick], valid[:, pick], radii_m=config.f_thresholds_m)
        row = {"CD_mm": m.chamfer_mm}
        row.update({f"F@{r * 100:g}cm_pct": m.fscore_pct[float(r)] for r in config.f_thresholds_m})
        return row

    def flow():
        tracks_2d = pred.projected_tracks_2d()
        gt_maps = world_points_from_depth(gt.depth, gt_K, gt.extrinsics)
        gt_tracks, inside = sample_tracks(gt_maps, torch.as_tensor(tracks_2d))
        gt_depth_at, _ = sample_tracks(torch.as_tensor(gt.depth, dtype=torch.float64)[..., None], torch.as_tensor(tracks_2d))
        visible = pred.tracks_visible & inside.numpy() & (gt_depth_at[..., 0].numpy() > 0)
        pred_maps = world_points_from_depth(pred.depths, pred.intrinsics, pred.extrinsics)
        weights = (not_flying[0] & (gt.depth[0] > 0)).astype(np.float64)
        m = flow3d_metrics(pred.tracks_3d, gt_tracks.numpy(), visible, align_pred=pred_maps[0].numpy(),
                           align_gt=gt_maps[0].numpy(), align_weights=weights,
                           thresholds_cm=tuple(100 * t for t in config.flow_thresholds_m))  # fmt: skip
        row = {"ADE_mm": m.ade_mm, "FDE_mm": m.fde_mm}
        row.update({f"P{t * 100:g}_pct": m.within_pct[float(100 * t)] for t in config.flow_thresholds_m})
        row["tracks"] = float(m.num_tracks)
        return row

    def camera():
        m = camera_metrics(pred.extrinsics, gt.extrinsics)
        s = config.camera_statistic
        return {"ATE_mm": getattr(m, f"ate_{s}_mm"), "RPE_T_mm": getattr(m, f"rpe_trans_{s}_mm"),
                "RPE_R_deg": getattr(m, f"rpe_rot_{s}_deg")}  # fmt: skip

    def depth():
        m = video_depth_metrics(pred.depths, gt.depth, not_flying, thresholds=config.depth_deltas)
        row = {"AbsRel_pct": m.abs_rel_pct}
        row.update({f"delta<{d:g}_pct": m.delta_pct[float(d)] for d in config.depth_deltas})
        return row

    attempt("pointcloud", config.pointcloud, have_points, need, pointcloud)
    attempt("flow3d", config.flow3d, have_points and pred.tracks_3d is not None,
            need if not have_points else "3D tracks in the outputs", flow)  # fmt: skip
    attempt("camera", config.camera, gt.extrinsics is not None, "ground-truth poses", camera)
    attempt("depth", config.depth, gt.depth is not None, "ground-truth depth", depth)
    return out


# ----------------------------------------------------------------------------- datasets


def load_ground_truth(shard_urls: Iterable[str]) -> tuple[dict[str, GroundTruth], list[str]]:
    """{key: GroundTruth} (pixel K as float64) of every clip with a `gt.npz` in the shards, and problems (unreadable shards, clips)."""
    from egomono4d.io import ShardFormatError, read_shard

    found: dict[str, GroundTruth] = {}
    problems: list[str] = []
    for url in shard_urls:
        try:
            for item in read_shard(url):
                if not hasattr(item, "frames"):
                    problems.append(f"{url}: ground-truth clip {item.key} unreadable: {item.reason}")
                    continue
                g = item.ground_truth
                if g is None:
                    continue
                K = None if g.intrinsics is None else np.asarray(g.intrinsics, np.float64)
                found[item.key] = GroundTruth(extrinsics=g.extrinsics, depth=g.depth, intrinsics=K)
        except ShardFormatError as error:
            problems.append(f"ground-truth shard {error}")
    return found, problems


def evaluate_dataset(
    name: str, outputs_url: str, ground_truth_urls: list[str], config: EvaluationConfig = EvaluationConfig(), log=print,
    on_clip=None,
) -> tuple[list[ClipEvaluation], list[str]]:
    """Evaluate every committed clip of `outputs_url` that has ground truth; report the others.
    `on_clip(key, done, total)`: after each committed clip (evaluated or not), for a progress bar."""
    from egomono4d.io import open_output

    gts, problems = load_ground_truth(ground_truth_urls)
    reader = open_output(outputs_url)
    evaluations = []
    keys = reader.keys()
    for done, key in enumerate(keys, 1):
        if key not in gts:
            problems.append(f"{name}: clip {key} has no ground truth in {', '.join(ground_truth_urls)}")
        else:
            evaluation = evaluate_clip(reader.clip(key), gts[key], config, dataset=name)
            for table, why in evaluation.missing.items():
                problems.append(f"{name}: clip {key}: {table} not evaluated: {why}")
            evaluations.append(evaluation)
            log(f"  {name}/{key}: " + ", ".join(f"{t}" for t in evaluation.values))
        if on_clip is not None:
            on_clip(key, done, len(keys))
    done = set(reader.keys())
    for key in sorted(set(gts) - done):
        failed = key in reader.failed_keys()
        problems.append(f"{name}: clip {key} has ground truth but no output ({'failed in the job' if failed else 'not in the outputs'})")
    return evaluations, problems


def summarize(evaluations: list[ClipEvaluation]) -> dict[str, list[dict]]:
    """Per table, one row per dataset: the mean of each column over the dataset's clips (and the clip count)."""
    tables: dict[str, list[dict]] = {}
    datasets = list(dict.fromkeys(e.dataset for e in evaluations))
    for table in TABLES:
        rows = []
        for dataset in datasets:
            values = [e.values[table] for e in evaluations if e.dataset == dataset and table in e.values]
            if not values:
                continue
            columns = list(dict.fromkeys(c for v in values for c in v))
            row = {"dataset": dataset, "clips": len(values)}
            for column in columns:
                numbers = [v[column] for v in values if column in v and v[column] is not None and math.isfinite(v[column])]
                row[column] = float(np.mean(numbers)) if numbers else float("nan")
            rows.append(row)
        if rows:
            tables[table] = rows
    return tables


# ----------------------------------------------------------------------------- writing

TITLES = {
    "pointcloud": "Point clouds (Chamfer distance in mm, not squared; F-score in %)",
    "flow3d": "3D flow (ADE / FDE in mm; P_δ: % within δ)",
    "camera": "Cameras (ATE, RPE translation in mm; RPE rotation in degrees; Δ = 1)",
    "depth": "Video depth (AbsRel in %; δ: % of pixels with max(p/g, g/p) below the threshold)",
}


def table_markdown(rows: list[dict]) -> str:
    """A markdown table of rows (dicts with the same keys); floats with 3 significant decimals."""
    columns = list(dict.fromkeys(c for r in rows for c in r))
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _csv(rows: list[dict]) -> str:
    columns = list(dict.fromkeys(c for r in rows for c in r))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def per_clip_rows(evaluations: list[ClipEvaluation]) -> list[dict]:
    rows = []
    for e in evaluations:
        row: dict = {"dataset": e.dataset, "clip": e.key}
        for table, values in e.values.items():
            row.update({f"{table}.{k}": v for k, v in values.items()})
        row["not_evaluated"] = "; ".join(f"{t}: {why}" for t, why in e.missing.items())
        rows.append(row)
    return rows


def write_report(result: EvaluationResult, directory: str | Path, formats: tuple[str, ...] = ("csv", "markdown")) -> list[Path]:
    """`<dir>/<table>.csv|.md`, `clips.csv`, `evaluation.md` (all tables + problems) and `evaluation.json`."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    sections = []
    for table, rows in result.tables.items():
        if "csv" in formats:
            (directory / f"{table}.csv").write_text(_csv(rows))
            written.append(directory / f"{table}.csv")
        if "markdown" in formats:
            text = f"## {TITLES[table]}\n\n{table_markdown(rows)}\n"
            (directory / f"{table}.md").write_text(text)
            written.append(directory / f"{table}.md")
            sections.append(text)
    clip_rows = per_clip_rows(result.clips)
    if clip_rows and "csv" in formats:
        (directory / "clips.csv").write_text(_csv(clip_rows))
        written.append(directory / "clips.csv")
    if "markdown" in formats:
        problems = "\n".join(f"- {p}" for p in result.problems) or "- none"
        summary = "# Evaluation\n\n" + ("\n".join(sections) or "No clip could be evaluated.\n")
        (directory / "evaluation.md").write_text(summary + f"\n## Not evaluated / problems\n\n{problems}\n")
        written.append(directory / "evaluation.md")
    payload = {"tables": result.tables, "clips": clip_rows, "problems": result.problems}
    (directory / "evaluation.json").write_text(json.dumps(payload, indent=1, default=float))
    written.append(directory / "evaluation.json")
    return written
