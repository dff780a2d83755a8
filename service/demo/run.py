"""`egomono4d demo`: sample shards → reconstruct on a local Ray cluster → evaluate → report.

Honest by construction: the synthetic RGB-D clips are reconstructed in `provided` depth mode
(their own metric depth; poses from flow + weighted Procrustes; no network weights), and the
real frames go through the network only when a checkpoint is named (`--checkpoint`,
`EGOMONO4D_CHECKPOINT` or the spec); otherwise the report says so plainly.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.demo.report import clip_pictures, write_markdown
from service.demo.samples import (
    REPO_ROOT,
    SyntheticSamples,
    build_real_shards,
    build_synthetic_shard,
    shared_data_dir,
)

JOBS = REPO_ROOT / "jobs"


@dataclass
class DemoOptions:
    """workdir: where shards, outputs and the report go; checkpoint: EgoMono4D weights for the real frames."""

    workdir: Path = Path("demo_output")
    checkpoint: str | None = None
    num_cpus: int = 2
    synthetic: SyntheticSamples = field(default_factory=SyntheticSamples)
    real_frames: bool = True
    real_clip_length: int = 16
    fit_real: bool = True  # without a checkpoint: fit the real frames per clip (depth.source fit, experimental)


@dataclass
class DemoResult:
    report: Path
    synthetic_summary: dict
    real_summary: dict | None
    tables: dict
    problems: list[str]
    seconds: float
    real_fit_summary: dict | None = None


def run_demo(options: DemoOptions, log=print) -> DemoResult:
    import ray

    started = time.perf_counter()
    work = Path(options.workdir).resolve()
    report_dir = work / "report"
    log(f"egomono4d demo -> {work}")
    log("[1/4] sample shards")
    shard, synthetic_info = build_synthetic_shard(work / "shards" / "synthetic", options.synthetic, log=log)
    own_ray = not ray.is_initialized()
    if own_ray:
        ray.init(address="local", num_cpus=options.num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)  # fmt: skip
    try:
        data = shared_data_dir() if options.real_frames else None
        real_ingest = None
        if data is not None:
            log(f"  real frames from {data}")
            real_ingest = build_real_shards(work / "shards" / "real", data, options.real_clip_length, log=log)
        elif options.real_frames:
            log("  no real frames found (../shared/data or $EGOMONO4D_SHARED/data): synthetic clips only")

        log("[2/4] reconstruct the synthetic RGB-D clips (provided depth) on local Ray")
        size = {"resolution.height": options.synthetic.height, "resolution.width": options.synthetic.width}
        synthetic = _run(JOBS / "demo.yaml", [str(shard)], work / "outputs" / "synthetic", size, log)
        checkpoint = options.checkpoint or os.environ.get("EGOMONO4D_CHECKPOINT") or None
        real = None
        real_fit = None
        if real_ingest is not None and real_ingest.num_clips:
            real_shards = [str(work / "shards" / "real" / s["name"]) for s in real_ingest.shards]
            if checkpoint:
                log(f"  reconstruct the real frames with the network (checkpoint {checkpoint})")
                real = _run(JOBS / "demo-real.yaml", real_shards, work / "outputs" / "real",
                            {"model.checkpoint": checkpoint}, log)  # fmt: skip
            else:
                log("  real frames not run through the network: no EgoMono4D checkpoint (set EGOMONO4D_CHECKPOINT or --checkpoint)")
                if options.fit_real:
                    log("  fit the real frames clip by clip instead (depth.source fit, experimental, RGB only)")
                    real_fit = _run(JOBS / "demo-fit.yaml", real_shards, work / "outputs" / "real-fit", {}, log)
    finally:
        if own_ray:
            ray.shutdown()

    log("[3/4] evaluate against ground truth")
    from egomono4d.evaluation import EvaluationResult, evaluate_dataset, summarize, write_report

    evaluations, problems = evaluate_dataset("synthetic-rgbd", synthetic.output, [str(shard)], log=log)
    result = EvaluationResult(evaluations, summarize(evaluations), problems)
    write_report(result, report_dir / "tables")

    log("[4/4] report")
    report = _write_report(report_dir, options, shard, synthetic_info, synthetic, real, real_ingest, checkpoint,
                           result, started, real_fit)  # fmt: skip
    seconds = time.perf_counter() - started
    log(f"done in {seconds:.0f} s: report {report}")
    return DemoResult(report, synthetic.to_dict(), None if real is None else real.to_dict(), result.tables,
                      problems, seconds, None if real_fit is None else real_fit.to_dict())  # fmt: skip


def _run(spec_path: Path, shards: list[str], output: Path, overrides: dict, log):
    from jobs.spec import load_spec
    from service.runtime import run_job

    spec = load_spec(spec_path, overrides={"inputs.shards": shards, "output.url": str(output), **overrides})
    summary = run_job(spec)
    skipped = f", {summary.shards_skipped} shard(s) already committed (skipped)" if summary.shards_skipped else ""
    log(f"  {spec.name}: {summary.clips_ok} clips ok, {summary.clips_failed} failed, {summary.frames} frames "
        f"in {summary.wall_s:.1f} s ({summary.frames_per_s:.1f} frames/s){skipped} -> {summary.output}")  # fmt: skip
    if summary.shards_quarantined:
        log(f"  WARNING: {summary.shards_quarantined} shard(s) quarantined: {summary.quarantined}")
    return summary


def _write_report(report_dir, options, shard, synthetic_info, synthetic, real, real_ingest, checkpoint, result,
                  started, real_fit=None) -> Path:  # fmt: skip
    from egomono4d.evaluation import TITLES, table_markdown
    from egomono4d.export.loading import find_input_frames, with_frames
    from egomono4d.io import open_output

    pictures_dir = report_dir / "images"
    sections = ["# egomono4d demo report"]
    honesty = [
        "**What is real here.** The synthetic clips were reconstructed in `provided` depth mode: their depth is the "
        "clips' own ground-truth depth, intrinsics are supplied, and the service solves the camera poses from DIS "
        "optical flow by confidence-weighted Procrustes, stitches the windows by Sim(3) and lifts 2D tracks to 3D "
        "flow. So the camera and 3D-flow numbers measure that pipeline; the depth numbers measure float16 storage "
        "and flying-pixel masking, and the point-cloud numbers both of those plus the pose error — none of it is a "
        "learned model's prediction."
    ]
    if checkpoint and real is not None:
        honesty.append(f"The real frames were reconstructed by the EgoMono4D network with the checkpoint `{checkpoint}`.")
    else:
        honesty.append(
            "**No EgoMono4D checkpoint was given** (`EGOMONO4D_CHECKPOINT` unset, no `--checkpoint`), so the network "
            "was not run and no network predictions are shown. Released weights are not bundled; with randomly "
            "initialised weights the model's output would be meaningless, so the demo does not pretend."
        )
        if real_fit is not None:
            honesty.append(
                "Instead, the real frames were reconstructed by an **experimental per-clip fit** (`depth.source: fit`, "
                "`egomono4d.fitting`): for each clip, depth, one focal length and the camera poses are found by gradient "
                "descent on the clip's own optical flow and point tracks (FlowMap-style; no learned weights, RGB only, "
                "up to scale). Each fitted clip is shown with its flow residual in pixels — how well its geometry "
                "explains the observed flow. There is no ground truth for these frames."
            )
    sections.append("\n\n".join(honesty))

    rows = [("synthetic RGB-D (provided depth)", synthetic)] + ([("real frames (network)", real)] if real else [])
    rows += [("real frames (per-clip fit, experimental)", real_fit)] if real_fit else []
    lines = ["## Jobs (this run)", "",
             "| job | clips ok | clips failed | frames | wall s | frames/s | shards skipped (done before) | quarantined | outputs |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, s in rows:
        lines.append(f"| {name} | {s.clips_ok} | {s.clips_failed} | {s.frames} | {s.wall_s:.1f} | {s.frames_per_s:.2f} | "
                     f"{s.shards_skipped} | {s.shards_quarantined} | `{s.output}` |")  # fmt: skip
    failed = _failed_clips(synthetic.output) + ([] if real is None else _failed_clips(real.output))
    failed += [] if real_fit is None else _failed_clips(real_fit.output)
    if failed:
        lines += ["", "Failed clips:", *[f"- `{key}`: {error}" for key, error in failed]]
    sections.append("\n".join(lines))

    metric_lines = ["## Metrics (synthetic clips vs ground truth)"]
    for table, table_rows in result.tables.items():
        metric_lines += ["", f"**{TITLES[table]}**", "", table_markdown(table_rows)]
    if not result.tables:
        metric_lines.append("\nNo clip could be evaluated.")
    if result.problems:
        metric_lines += ["", "Not evaluated / problems:", *[f"- {p}" for p in result.problems]]
    metric_lines.append(f"\nCSV / markdown tables: `{report_dir / 'tables'}` (per clip: `clips.csv`).")
    sections.append("\n".join(metric_lines))

    reader = open_output(synthetic.output)
    gt_poses = _gt_poses(shard)
    clip_lines = ["## Clips"]
    for key in reader.keys():
        clip = with_frames(reader.clip(key), find_input_frames([str(shard)], key))
        pics = clip_pictures(clip, gt_poses.get(key), pictures_dir)
        info = synthetic_info.get(key, {})
        clip_lines += ["", f"### {key}",
                       f"{clip.num_frames} frames {clip.width}×{clip.height}; scene extent {info.get('scene_extent_m', float('nan')):.2f} m, "
                       f"dynamic pixels {100 * info.get('dynamic_fraction', float('nan')):.1f} %", ""]  # fmt: skip
        for kind, caption in (("previews", "RGB, depth (turbo: near blue, far red) and confidence of frames 0, T/2, T−1"),
                              ("flow3d", "2D tracks of the 3D flow labels, drawn up to each frame"),
                              ("trajectory", "camera path, top view: ground truth vs reconstruction (Sim(3)-aligned)"),
                              ("snapshot", "4D snapshot: all frames' points, camera path, frustums, 3D tracks")):  # fmt: skip
            if kind in pics.files:
                clip_lines += [f"![{caption}](images/{pics.files[kind]})", f"*{caption}*", ""]
    sections.append("\n".join(clip_lines))

    real_lines = ["## Real frames"]
    if real_ingest is None:
        real_lines.append("No real frames were found (`../shared/data`, or `$EGOMONO4D_SHARED/data`).")
    else:
        real_lines.append(f"`shards make` turned the sample folders into {real_ingest.num_clips} clips "
                          f"({real_ingest.num_frames} frames, reference 300×400 resize + 288×384 crop) in "
                          f"{len(real_ingest.shards)} shard(s) under `{real_ingest.output}`.")  # fmt: skip
        if real is None:
            real_lines.append("They were **not reconstructed by the network**: no checkpoint. Run `EGOMONO4D_CHECKPOINT="
                              "/path/to/egomono4d.ckpt egomono4d demo` to reconstruct them with the network.")  # fmt: skip
        else:
            real_lines.append(f"Reconstructed by the network: outputs in `{real.output}`.")
        if real_ingest.problems:
            real_lines += ["Problems:", *[f"- {p}" for p in real_ingest.problems]]
    sections.append("\n\n".join(real_lines))
    if real_fit is not None:
        sections.append(_fit_section(real_fit, real_ingest, pictures_dir))

    files = "\n".join(f"- `{f}`" for f in reader.files("frames") + reader.files("tracks3d") + reader.files("clips"))
    sections.append(
        "## Where the outputs are\n\n"
        f"Parquet files (one per input shard and table; conventions in `docs/formats.md`):\n\n{files}\n\n"
        "Read them with `egomono4d.io.open_output(url)`, or directly:\n\n"
        f"```\npython -c \"import duckdb; print(duckdb.sql(\\\"select clip_key, count(*) from "
        f"'{synthetic.output}/frames/*.parquet' group by 1\\\"))\"\n"
        f"egomono4d view {synthetic.output} --clip {reader.keys()[0] if reader.keys() else 'KEY'} --png snapshot.png\n"
        f"egomono4d export {synthetic.output} --format colmap --out export/\n"
        f"egomono4d eval jobs/eval-demo.yaml\n```"
    )
    sections.append(f"*Demo ran in {time.perf_counter() - started:.0f} s on {options.num_cpus} CPUs.*")
    return write_markdown(report_dir / "README.md", sections)


def _fit_section(real_fit, real_ingest, pictures_dir: Path) -> str:
    """The report's section on the per-clip fits of the real frames: residuals, focal, pictures."""
    from egomono4d.correspondence import FlowConfig, get_flow_provider
    from egomono4d.export.loading import find_input_frames, fit_frames, with_frames
    from egomono4d.fitting.residuals import flow_residual_px
    from egomono4d.io import open_output

    reader = open_output(real_fit.output)
    shards = [str(Path(real_ingest.output) / s["name"]) for s in real_ingest.shards]
    lines = ["## Real frames — per-clip fit (experimental)", "",
             "Depth, focal length and poses of each clip fitted to its own DIS flow and flow-chain tracks "
             "(`jobs/demo-fit.yaml`: 72×96, 120 closed-form steps then 100 bundle-adjustment steps per window of 16 "
             "frames; `egomono4d.fitting`, docs/fitting.md). "
             "Up to scale; no ground truth exists for these frames. *Residual*: mean end-point error (px at 72×96) of "
             "the flow the fitted depth and camera motion induce against the observed DIS flow (forward-backward "
             "consistent pixels; hands and moving objects raise it) — *constant depth* is the same figure for a flat "
             "scene at the fitted cameras' median depth, the floor a fit must beat.", "",
             "| clip | frames | residual px | constant depth px | focal px (fitted) |", "|---|---|---|---|---|"]  # fmt: skip
    pictures = []
    flow = get_flow_provider(FlowConfig())
    for key in reader.keys():
        result = reader.clip(key)
        frames = find_input_frames(shards, key)
        if frames is not None:  # the shards hold native frames; the fit ran at the spec's resolution
            frames = fit_frames(frames, result.depths.shape[1], result.depths.shape[2])
        clip = with_frames(result, frames)
        residual = flat = float("nan")
        if frames is not None:
            flows = flow.compute(frames)
            residual, _ = flow_residual_px(result.depths, result.intrinsics, result.extrinsics, flows)
            flat_depth = np.full_like(result.depths, float(np.median(result.depths)))
            flat, _ = flow_residual_px(flat_depth, result.intrinsics, result.extrinsics, flows)
        lines.append(f"| `{key}` | {clip.num_frames} | {residual:.3f} | {flat:.3f} | {float(result.intrinsics[0, 0, 0]):.1f} |")
        pics = clip_pictures(clip, None, pictures_dir)
        pictures += ["", f"### {key} (per-clip fit, residual {residual:.3f} px)", ""]
        for kind, caption in (("previews", "RGB, fitted depth (turbo: near blue, far red) and confidence of frames 0, T/2, T−1"),
                              ("trajectory", "fitted camera path, top view (up to scale)"),
                              ("snapshot", "4D snapshot of the fit: all frames' points, camera path, frustums")):  # fmt: skip
            if kind in pics.files:
                pictures += [f"![{caption}](images/{pics.files[kind]})", f"*{caption}*", ""]
    if not reader.keys():
        lines.append("| (no clip was fitted) | | | | |")
    return "\n".join(lines + pictures)


def _failed_clips(output: str) -> list[tuple[str, str]]:
    """(key, error) of the failed clips of an output root (from its `clips` tables)."""
    from egomono4d.io import open_output

    table = open_output(output).table("clips").to_pylist()
    return [(row["clip_key"], row["error"]) for row in table if row["status"] != "ok"]


def _gt_poses(shard: Path) -> dict:
    from egomono4d.evaluation import load_ground_truth

    gts, _ = load_ground_truth([str(shard)])
    return {key: g.extrinsics for key, g in gts.items() if g.extrinsics is not None}
