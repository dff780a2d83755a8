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
    parser.add_argument("--json", action="store_true",
                        help="print the run's result as JSON (metrics, checkpoint, final weights) instead of the summary")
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
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print("\n".join(train_summary_lines(spec.name, result, args.spec)))
    return 0


def train_summary_lines(name: str, result: dict, spec_path: str) -> list[str]:
    """The human summary of a finished training run (`result`: what `run_training` returns): the last
    reported step and losses, where the weights are, and the command that uses them."""
    metrics = result.get("metrics") or {}
    step = metrics.get("step")
    losses = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and ("loss" in k or k.startswith("val"))}
    shown = ", ".join(f"{k} {float(v):.4g}" for k, v in sorted(losses.items())[:6]) or "no losses reported"
    out = [f"egomono4d train {name}: OK — " + (f"{int(step)} steps" if isinstance(step, (int, float)) else "done")]
    out.append(f"  last step   {shown}")
    out.append(f"  checkpoint  {result.get('checkpoint') or '-'}")
    out.append(f"  weights     {result.get('final')}")
    out.append(f"  next        egomono4d run SPEC --set model.checkpoint={result.get('final')}")
    out.append(f"              egomono4d train {spec_path}   # the same command resumes or extends the run")
    return out
