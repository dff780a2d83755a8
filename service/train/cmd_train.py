"""`egomono4d train SPEC`: train / fine-tune EgoMono4D on Ray Train (a `kind: train` spec).

Exit codes: 0 trained (final checkpoint written); 1 training failed; 2 bad spec or inputs.
Rerunning the same command resumes from the run's newest checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys

from egomono4d.commit import SpecChangedError
from jobs.spec import SpecError
from jobs.train import load_train_spec
from service.cli.cmd_run import parse_overrides


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="train spec (YAML or JSON, `kind: train`; see docs/training.md)")
    parser.add_argument("--dry-run", action="store_true", help="validate, count samples and steps; start nothing")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a spec field, e.g. --set optim.steps=100 (value parsed as YAML)")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local cluster)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local cluster (default: all)")
    parser.add_argument("--num-gpus", type=int, default=None, help="GPUs of the local cluster")
    parser.add_argument("--dashboard", action="store_true", help="start the Ray dashboard (127.0.0.1) locally")
    parser.add_argument("--no-progress", action="store_true",
                        help="no per-step bar with the loss (also off when stderr is not a TTY)")


def run(args: argparse.Namespace) -> int:
    try:
        spec = load_train_spec(args.spec, parse_overrides(args.set))
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from service.train.driver import (  # start-up cost: Ray and torch, not for --help or a bad spec
        MissingGroundTruth,
        dry_run,
        run_training,
    )

    if args.dry_run:
        try:
            report = dry_run(spec)
        except (FileNotFoundError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print("\n".join(report.lines()))
        return 0 if not report.problems else 2
    import ray

    from service.runtime.cluster import init_ray  # with `import ray` above: not for a dry run

    started = init_ray(args.address, args.num_cpus, args.num_gpus, dashboard=args.dashboard, log_to_driver=True)
    try:
        result = run_training(spec, progress=not args.no_progress)
    except (SpecChangedError, MissingGroundTruth, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the run failed (after FailureConfig's restarts): say why, exit 1
        print(f"error: training failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if started:
            ray.shutdown()
    print(json.dumps({k: v for k, v in result.items()}, indent=2, default=str))
    return 0
