"""`egomono4d shards make INPUT... --output DIR`: frame folders / videos → clip shards (on local Ray).

`egomono4d shards make ROOT --dataset epic-kitchens-100|ego4d|hoi4d …`: a dataset as its publisher
ships it → one clip per action segment / narration / sequence (docs/datasets.md)."""

from __future__ import annotations

import argparse
import sys

from jobs.errors import SpecError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="*",
                        help="image folders (any tree, e.g. rgb_frames/) and/or video files; with --dataset: its ROOT")  # fmt: skip
    parser.add_argument("--output", "-o", default=None, help="folder or fsspec URL for the shards")
    parser.add_argument("--spec", default=None,
                        help="a `kind: ingest` spec (jobs/*.ingest.yaml): dataset, clips and shards options")  # fmt: skip
    parser.add_argument("--clip-length", type=int, default=16, help="frames per clip after subsampling (16)")
    parser.add_argument("--clip-stride", type=int, default=None, help="subsampled frames between clip starts")
    parser.add_argument("--frame-step", type=int, default=1, help="keep every k-th source frame (1)")
    parser.add_argument("--target-fps", type=float, default=None, help="subsample each sequence to about this fps")
    parser.add_argument("--fps", type=float, default=30.0, help="fps of image folders (videos know theirs; 30)")
    parser.add_argument("--min-clip-frames", type=int, default=4, help="drop a tail clip shorter than this (4)")
    parser.add_argument("--keep-native", action="store_true",
                        help="keep native resolution (default: reference 300x400 resize + 288x384 crop)")  # fmt: skip
    parser.add_argument("--depth-root", default=None,
                        help="depth folder mirroring the image tree (.npy metres or 16-bit .png)")  # fmt: skip
    parser.add_argument("--depth-units-per-metre", type=float, default=1000.0, help="for 16-bit depth PNGs (1000)")
    parser.add_argument("--intrinsics", default=None,
                        help="JSON pixel K (3x3 or fx/fy/cx/cy) of the native frames, for all inputs")  # fmt: skip
    parser.add_argument("--target-shard-mb", type=float, default=256.0, help="approximate shard size (256)")
    parser.add_argument("--clips-per-shard", type=int, default=None, help="exact clips per shard (overrides size)")
    parser.add_argument("--frame-format", choices=("jpg", "png", "mp4"), default="jpg",
                        help="how frames are stored in the shard: jpg (default; lossy, small), png (lossless), "
                             "mp4 (one mp4v video per clip; lossy)")
    parser.add_argument("--prefix", default="clips", help="shard name prefix (clips-000000.tar, ...)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray cluster")
    parser.add_argument("--no-ray", action="store_true", help="write shards in this process (no Ray)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress bar of shards written (default: on a terminal)")  # fmt: skip
    data = parser.add_argument_group("datasets as distributed (docs/datasets.md)")
    data.add_argument("--dataset", choices=("epic-kitchens-100", "ego4d", "hoi4d"), default=None,
                      help="read ROOT in this dataset's layout: one clip per annotated segment")  # fmt: skip
    data.add_argument("--annotations", nargs="+", default=[], help="EPIC: EPIC_100_train.csv / EPIC_100_validation.csv")
    data.add_argument("--participants", nargs="+", default=[], help="EPIC: only these participants (P01 ...)")
    data.add_argument("--videos", nargs="+", default=[], help="EPIC video ids / Ego4D video_uids to keep")
    source = data.add_mutually_exclusive_group()
    source.add_argument("--narrations", action="store_const", dest="ego4d_source", const="narrations",
                        help="Ego4D: a clip around each narration (default)")  # fmt: skip
    source.add_argument("--fho", action="store_const", dest="ego4d_source", const="fho",
                        help="Ego4D: a clip per FHO narrated action (fho_main.json, with critical frames)")  # fmt: skip
    data.add_argument("--canonical-clips", action="store_true",
                      help="Ego4D --fho: read v2/clips/<clip_uid>.mp4 (clip-relative frames) instead of v2/full_scale")  # fmt: skip
    data.add_argument("--narration-passes", nargs="+", default=["narration_pass_1"], help="Ego4D narration passes")
    data.add_argument("--window", type=float, nargs=2, default=(1.0, 1.0), metavar=("BEFORE", "AFTER"),
                      help="Ego4D narrations: seconds before / after the timestamp (1 1)")  # fmt: skip
    data.add_argument("--context", type=float, nargs=2, default=(0.0, 0.0), metavar=("BEFORE", "AFTER"),
                      help="seconds of context added before / after every segment (0 0)")  # fmt: skip
    data.add_argument("--max-seconds", type=float, default=None,
                      help="longest clip: longer segments become overlapping, linked parts")  # fmt: skip
    data.add_argument("--overlap-seconds", type=float, default=0.5, help="overlap of consecutive parts (0.5)")
    data.add_argument("--dry-run", action="store_true", help="print clips, frames and a compute estimate; write nothing")
    data.add_argument("--seconds-per-frame", type=float, default=None,
                      help="reconstruction cost per frame for the dry run's budget (from `egomono4d bench pipeline`)")  # fmt: skip
    data.add_argument("--bench-json", default=None,
                      help="the budget from an `egomono4d bench pipeline --json FILE` result (its end_to_end_fps)")  # fmt: skip


def _dataset_plan(args: argparse.Namespace):
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.datasets.plan import SegmentPlanConfig
    from service.ingest.datasets import Ego4DConfig, EpicKitchensConfig, HOI4DConfig, get_dataset_plan

    if len(args.inputs) != 1:
        raise ValueError(f"--dataset {args.dataset}: give exactly one ROOT, got {len(args.inputs)} inputs")
    # options of the fixed-length cutting that a dataset's own segments replace: refused, never ignored
    ignored = [flag for flag, value, default in (
        ("--clip-length", args.clip_length, 16), ("--clip-stride", args.clip_stride, None),
        ("--frame-step", args.frame_step, 1), ("--fps", args.fps, 30.0), ("--depth-root", args.depth_root, None),
        ("--intrinsics", args.intrinsics, None)) if value != default]  # fmt: skip
    if ignored:
        raise ValueError(f"--dataset {args.dataset}: {', '.join(ignored)} do not apply (clips are the dataset's "
                         "segments; fps, depth and intrinsics come from its files) — use --target-fps, --context, "
                         "--max-seconds")  # fmt: skip
    root = args.inputs[0]
    if args.dataset == "epic-kitchens-100":
        cfg = EpicKitchensConfig(root=root, annotations=tuple(args.annotations), participants=tuple(args.participants),
                                 videos=tuple(args.videos))  # fmt: skip
    elif args.dataset == "ego4d":
        cfg = Ego4DConfig(root=root, source=args.ego4d_source or "narrations", passes=tuple(args.narration_passes),
                          before=args.window[0], after=args.window[1], videos=tuple(args.videos),
                          canonical_clips=args.canonical_clips)  # fmt: skip
    else:
        cfg = HOI4DConfig(root=root)
    segment = SegmentPlanConfig(context_before=args.context[0], context_after=args.context[1],
                                target_fps=args.target_fps, max_seconds=args.max_seconds,
                                overlap_seconds=args.overlap_seconds, min_frames=args.min_clip_frames)  # fmt: skip
    return get_dataset_plan(cfg, segment)


def _apply_spec(args: argparse.Namespace) -> None:
    """Fill the dataset options of `args` from a `kind: ingest` spec (jobs/ingest.py)."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from jobs.ingest import load_ingest_spec

    spec = load_ingest_spec(args.spec)
    d, c, s = spec.dataset, spec.clips, spec.shards
    args.inputs, args.dataset, args.annotations = [d.root], d.name, list(d.annotations)
    args.participants, args.videos, args.ego4d_source = list(d.participants), list(d.videos), d.source
    args.narration_passes, args.window, args.canonical_clips = list(d.passes), tuple(d.window), d.canonical_clips
    args.context, args.target_fps, args.max_seconds = tuple(c.context), c.target_fps, c.max_seconds
    args.overlap_seconds, args.min_clip_frames = c.overlap_seconds, c.min_frames
    args.output = args.output or s.output
    args.frame_format, args.target_shard_mb, args.keep_native = s.frame_format, s.target_shard_mb, s.preprocessing == "native"


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    import ray

    from service.ingest import IngestConfig, Preprocessing, discover, load_intrinsics, make_shards
    from service.ingest.datasets import dry_run_summary, seconds_per_frame_from_bench

    try:
        if args.spec:
            _apply_spec(args)
        if not args.inputs:
            raise ValueError("give input folders / videos (or a dataset ROOT with --dataset, or --spec FILE)")
        if not args.output:
            raise ValueError("give --output DIR (or a spec with shards.output)")
    except (ValueError, SpecError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        K = load_intrinsics(args.intrinsics) if args.intrinsics else None
        config = IngestConfig(
            clip_length=args.clip_length, clip_stride=args.clip_stride, frame_step=args.frame_step,
            target_fps=args.target_fps, min_clip_frames=args.min_clip_frames,
            preprocessing=Preprocessing("native" if args.keep_native else "reference"),
            target_shard_mb=args.target_shard_mb, clips_per_shard=args.clips_per_shard,
            frame_format=args.frame_format, shard_prefix=args.prefix,
            depth_units_per_metre=args.depth_units_per_metre,
        )  # fmt: skip
        dataset = None
        if args.dataset is not None:
            dataset = _dataset_plan(args)
            sequences, problems = [], []
        else:
            sequences, problems = discover(args.inputs, fps=args.fps, depth_root=args.depth_root, intrinsics=K)
    except (ValueError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if dataset is not None:
        for issue in dataset.issues:
            print(f"warning: [{issue.kind}] {issue.message}", file=sys.stderr)
        try:
            cost, where = args.seconds_per_frame, "--seconds-per-frame"
            if args.bench_json:
                cost, where = seconds_per_frame_from_bench(args.bench_json), f"measured: {args.bench_json}"
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        print(dry_run_summary(dataset, cost, where if cost is not None else ""))
        if args.dry_run:
            return 0
        if not dataset.clips:
            print(f"error: --dataset {args.dataset}: no clip left to write (see the warnings above)", file=sys.stderr)
            return 2
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    if not sequences and dataset is None:
        print("error: no image folders or readable videos found in " + ", ".join(args.inputs), file=sys.stderr)
        return 2
    executor = "local" if args.no_ray else "ray"
    started_ray = False
    if executor == "ray":
        if not ray.is_initialized():
            ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)  # fmt: skip
            started_ray = True
    try:
        report = make_shards(
            sequences, config, args.output, executor=executor, problems=problems, progress=args.progress,
            clips=None if dataset is None else dataset.clips, dataset=None if dataset is None else dataset.report(),
        )
    finally:
        if started_ray:
            ray.shutdown()
    for problem in report.problems[len(problems):]:
        print(f"warning: {problem}", file=sys.stderr)
    print(f"{len(report.shards)} shards ({len(report.written)} written, {len(report.skipped)} already done), "
          f"{report.num_clips} clips, {report.num_frames} frames in {report.seconds:.1f} s -> {args.output}/index.json")  # fmt: skip
    if report.problems:
        print(f"{len(report.problems)} problem(s) reported above; those files were skipped", file=sys.stderr)
    return 0
