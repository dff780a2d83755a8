"""`egomono4d shards make INPUT... --output DIR`: frame folders / videos → clip shards (on local Ray)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", help="image folders (any tree, e.g. rgb_frames/) and/or video files")
    parser.add_argument("--output", "-o", required=True, help="folder or fsspec URL for the shards")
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
    parser.add_argument("--frame-format", choices=("jpg", "png", "mp4"), default="jpg")
    parser.add_argument("--prefix", default="clips", help="shard name prefix (clips-000000.tar, ...)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray cluster")
    parser.add_argument("--no-ray", action="store_true", help="write shards in this process (no Ray)")


def run(args: argparse.Namespace) -> int:
    from service.ingest import IngestConfig, Preprocessing, discover, load_intrinsics, make_shards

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
        sequences, problems = discover(args.inputs, fps=args.fps, depth_root=args.depth_root, intrinsics=K)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    if not sequences:
        print("error: no image folders or readable videos found in " + ", ".join(args.inputs), file=sys.stderr)
        return 2
    executor = "local" if args.no_ray else "ray"
    started_ray = False
    if executor == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)  # fmt: skip
            started_ray = True
    try:
        report = make_shards(sequences, config, args.output, executor=executor, problems=problems)
    finally:
        if started_ray:
            import ray

            ray.shutdown()
    for problem in report.problems[len(problems):]:
        print(f"warning: {problem}", file=sys.stderr)
    print(f"{len(report.shards)} shards ({len(report.written)} written, {len(report.skipped)} already done), "
          f"{report.num_clips} clips, {report.num_frames} frames in {report.seconds:.1f} s -> {args.output}/index.json")  # fmt: skip
    if report.problems:
        print(f"{len(report.problems)} problem(s) reported above; those files were skipped", file=sys.stderr)
    return 0
