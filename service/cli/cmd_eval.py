"""`egomono4d eval SPEC`: reconstruct outputs + ground-truth shards → the paper's tables (CSV + markdown)."""

from __future__ import annotations

import argparse
import sys

from jobs.errors import SpecError
from service.runtime.progress import clip_progress


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="evaluate spec (YAML/JSON, see docs/job-spec.md and jobs/eval*.yaml)")
    parser.add_argument("--report", default=None, help="override report.url (folder for the tables)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (also off when not a TTY)")


def config_from_spec(spec):
    """`jobs.evaluate.EvaluateJob` → `egomono4d.evaluation.EvaluationConfig`."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.evaluation import EvaluationConfig

    m = spec.metrics
    return EvaluationConfig(
        pointcloud=m.point_cloud.enabled, flow3d=m.flow3d.enabled, camera=m.camera.enabled, depth=m.depth.enabled,
        f_thresholds_m=tuple(m.point_cloud.f_thresholds_m), max_points=m.point_cloud.max_points,
        flow_thresholds_m=tuple(m.flow3d.thresholds_m), camera_statistic=m.camera.statistic,
        depth_deltas=tuple(m.depth.delta_thresholds),
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.evaluation import (
        EvaluationResult,
        evaluate_dataset,
        summarize,
        table_markdown,
        write_report,
    )
    from jobs.evaluate import load_evaluate_spec

    try:
        spec = load_evaluate_spec(args.spec)
    except SpecError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    config = config_from_spec(spec)
    evaluations, problems = [], []
    for dataset in spec.datasets:
        print(f"evaluating {dataset.name}: outputs {dataset.outputs}")
        try:
            ground_truth = dataset.ground_truth_urls()  # globs and brace ranges, like inputs.shards
            print(f"  ground truth: {len(ground_truth)} shard(s)")
            with clip_progress(None, f"eval {dataset.name}", enabled=not args.no_progress) as bar:
                def moved(_key, _done, total, bar=bar):
                    bar.set_total(total)
                    bar.clip_done()

                found, issues = evaluate_dataset(dataset.name, dataset.outputs, ground_truth, config,
                                                 log=bar.write, on_clip=moved)
        except FileNotFoundError as error:
            problems.append(f"{dataset.name}: {error}")
            print(f"warning: {dataset.name}: {error}", file=sys.stderr)
            continue
        evaluations += found
        problems += issues
    result = EvaluationResult(evaluations, summarize(evaluations), problems)
    directory = args.report or spec.report.url
    write_report(result, directory, tuple(spec.report.formats))
    for table, rows in result.tables.items():
        print(f"\n{table}\n{table_markdown(rows)}")
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    print(f"\n{len(evaluations)} clips evaluated, {len(problems)} problem(s); tables in {directory}")
    if not evaluations:
        print("error: no clip could be evaluated (see the problems above)", file=sys.stderr)
        return 1
    return 0
