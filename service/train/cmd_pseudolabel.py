"""`egomono4d pseudolabel SPEC`: pseudo-label clip shards (a `kind: pseudolabel` spec) on the service runtime
(a local Ray cluster, or `--address`), exactly like `egomono4d run` runs a reconstruction.

Exit codes: 0 every shard committed; 1 some shard quarantined; 2 bad spec or inputs, another driver holds the
output's lease, or the output holds another spec. Rerunning resumes.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="pseudolabel spec (YAML or JSON, `kind: pseudolabel`)")
    parser.add_argument("--output", help="override output.url")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a spec field (value parsed as YAML)")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local cluster)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local cluster (default: all)")
    parser.add_argument("--num-gpus", type=int, default=None, help="GPUs of the local cluster")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.spec import SpecError
    from service.cli.cmd_run import parse_overrides

    try:
        overrides = parse_overrides(args.set)
        if args.output:
            overrides["output.url"] = args.output
        spec = load_pseudolabel_spec(args.spec, overrides)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    import ray

    from service.runtime import JobError
    from service.train.cluster import init_ray
    from service.train.pseudolabel import run_pseudolabel_job

    started = init_ray(args.address, args.num_cpus, args.num_gpus)
    try:
        summary = run_pseudolabel_job(spec, progress=not args.no_progress)
    except (JobError, SpecError, FileNotFoundError) as exc:  # SpecChangedError is a JobError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        if started:
            ray.shutdown()
    print(json.dumps(summary.to_dict(), indent=2))
    return 1 if summary.shards_quarantined else 0
