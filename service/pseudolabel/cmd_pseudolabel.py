"""`egomono4d pseudolabel SPEC`: pseudo-label clip shards (a `kind: pseudolabel` spec) on the service runtime
(a local Ray cluster, or `--address`), exactly like `egomono4d run` runs a reconstruction — the same
options, `--dry-run` (inputs, a few clips decoded, the plan against the cluster, the output's writability)
and exit codes.

Exit codes: 0 every shard committed; 1 some shard quarantined; 2 bad spec or inputs, an unwritable output,
a plan the cluster cannot schedule, another driver holding the output's lease, or an output of another spec
(one line on stderr). Rerunning resumes.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from service.cli.cmd_run import add_arguments as run_arguments

    run_arguments(parser)
    for action in parser._actions:
        if action.dest == "spec":
            action.help = "pseudolabel spec (YAML or JSON, `kind: pseudolabel`)"


def run(args: argparse.Namespace) -> int:
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.spec import SpecError
    from service.cli.cmd_run import dry_run_command, parse_overrides, run_spec

    try:
        overrides = parse_overrides(args.set)
        if args.output:
            overrides["output.url"] = args.output
        spec = load_pseudolabel_spec(args.spec, overrides)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        return dry_run_command(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                               manifest=args.cluster_manifest)
    return run_spec(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                    progress=not args.no_progress, dashboard=args.dashboard)
