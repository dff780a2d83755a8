"""`egomono4d run SPEC`: run a reconstruct job on a local Ray cluster (or `--address` an existing one).

Exit codes (`service.cli.exit_codes`, docs/operations.md): 0 every clip ok; 1 some shard was quarantined;
2 the job cannot run (bad spec or inputs, an unwritable output, a plan the cluster cannot schedule, an
output of another spec): one line on stderr; 3 the job finished but clips failed (how many and the top
reasons on stderr; `--allow-failed-clips` accepts some). `--dry-run` exits with the code the run would.
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from jobs.errors import SpecError
from service.cli.exit_codes import (
    CANNOT_RUN,
    CLIPS_FAILED,
    OK,
    SHARDS_QUARANTINED,
    FailedClipsAllowance,
    failed_clip_reasons,
    job_exit_code,
    output_clip_counts,
    top_reasons,
    without_key,
)
from service.cli.job_summary import failure_lines, summary_lines
from service.kuberay import cluster_of_manifest
from service.runtime import cluster as local_ray  # through the module: tests stand in for init_ray
from service.runtime.dry_run import dry_run, preflight


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="job spec (YAML or JSON)")
    parser.add_argument("--dry-run", action="store_true", help="list shards, validate a sample, estimate; start nothing")
    parser.add_argument("--output", help="override output.url")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a spec field, e.g. --set resources.model_replicas=2 (value parsed as YAML)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: start a local cluster; 'auto' inside a Ray job)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local cluster (default: all)")
    parser.add_argument("--num-gpus", type=int, default=None, help="GPUs of the local cluster")
    parser.add_argument("--cluster-manifest", default=None, metavar="YAML",
                        help="--dry-run: check the plan against a KubeRay RayCluster/RayJob manifest's cluster "
                             "(head + worker groups at maxReplicas) instead of this machine")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (also off when stderr is not a TTY)")
    parser.add_argument("--json", action="store_true", help="print summary.json instead of the human summary")
    parser.add_argument("--allow-failed-clips", nargs="?", const="all", default=None, metavar="FRACTION",
                        help="exit 0 although clips failed, up to this share of the job's clips (e.g. 5%%, 0.05; "
                             "no value: any number)")
    parser.add_argument("--dashboard", action="store_true", help="start the Ray dashboard (127.0.0.1) locally")


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from jobs.spec import load_spec

    return load_and_run(args, load_spec)


def load_and_run(args: argparse.Namespace, load) -> int:
    """`run` / `pseudolabel`: the spec loaded by `load(path, overrides)` with `--set` / `--output`, then
    `run_or_dry_run`; a spec or flag error is one line and exit 2."""
    try:
        overrides = parse_overrides(args.set)
        if args.output:
            overrides["output.url"] = args.output
        spec = load(args.spec, overrides)
        allowance = FailedClipsAllowance.parse(args.allow_failed_clips)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_or_dry_run(spec, args, allowance)


def run_or_dry_run(spec, args: argparse.Namespace, allowance) -> int:
    """The `run` / `pseudolabel` body once the spec is loaded: the preflight both share, then either."""
    if args.dry_run:
        return dry_run_command(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                               manifest=args.cluster_manifest, allowance=allowance)
    refused = preflight_refusal(spec)
    if refused:
        print(f"error: {refused}", file=sys.stderr)
        return CANNOT_RUN
    return run_spec(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                    progress=not args.no_progress, dashboard=args.dashboard, allowance=allowance,
                    as_json=getattr(args, "json", False))


def preflight_refusal(spec) -> str | None:
    """What the run refuses before starting Ray (the dry run checks the same): inputs that are not clip
    shards (videos, frame folders: the `shards make` command to run), an output of another spec."""
    try:
        return preflight(spec)
    except (FileNotFoundError, SpecError, ValueError) as exc:
        return _one_line(exc)


def dry_run_command(spec, *, address=None, num_cpus=None, num_gpus=None, manifest=None,
                    allowance: FailedClipsAllowance | None = None) -> int:
    """The run minus the work: the preflight (inputs are shards, the output's spec hash), the inputs
    listed and a sample decoded and validated at model resolution as the run's prepare stage does, the
    plan's resource demands against the cluster (`--address`, else this machine) and the output's
    writability. Exits with the code the run would: 2 what it refuses, 1 unreadable shards (the run
    quarantines them), 3 clips the run would fail (one line each, the run's reason)."""
    refused = preflight_refusal(spec)
    if refused:
        print(f"error: {refused}", file=sys.stderr)
        return CANNOT_RUN
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from service.runtime.plan import check_feasibility, check_output_writable, cluster_of_ray, local_cluster

    try:
        report = dry_run(spec)
    except (FileNotFoundError, SpecError, ValueError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return CANNOT_RUN
    print("\n".join(report.lines()))
    if manifest:
        cluster = cluster_of_manifest(manifest)
    elif address:
        import ray  # seconds: only to ask a running cluster

        ray.init(address=address, log_to_driver=False)
        try:
            cluster = cluster_of_ray()
        finally:
            ray.shutdown()
    else:
        cluster = local_cluster(num_cpus, num_gpus)
    problems = check_feasibility(spec, cluster)
    unwritable = check_output_writable(spec.output.url)
    if unwritable:
        problems.append(unwritable)
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    if problems:
        return 2
    totals: dict[str, float] = {}
    for res in cluster.values():
        for k, v in res.items():
            totals[k] = totals.get(k, 0.0) + v
    shown = ", ".join(f"{k}: {totals[k]:g}" for k in ("CPU", "GPU") if k in totals)
    print(f"plan             feasible on {len(cluster)} node(s) ({shown})")
    if report.unreadable:
        return SHARDS_QUARANTINED
    allowed = (allowance or FailedClipsAllowance()).allows(len(report.failed_clips), report.sampled_clips)
    if report.failed_clips and not allowed:
        print(f"error: {len(report.failed_clips)} of {report.sampled_clips} sampled clip(s) would fail; top reasons:",
              file=sys.stderr)
        for reason, n in top_reasons([without_key(k.rsplit("#", 1)[-1], why) for k, why in report.failed_clips.items()]):
            print(f"  {n} x {reason}", file=sys.stderr)
        return CLIPS_FAILED
    return OK


def _one_line(exc: BaseException) -> str:
    return " ".join(ln.strip() for ln in str(exc).splitlines() if ln.strip())


def run_spec(spec, *, address=None, num_cpus=None, num_gpus=None, progress=True, dashboard=False,
             allowance: FailedClipsAllowance | None = None, as_json: bool = False) -> int:
    """Run the job; print the human summary (or summary.json with `as_json`); the exit code says what
    happened (`service.cli.exit_codes`); `progress`: the runtime's own per-clip bar (`run_job(progress=...)`)."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    import ray

    from service.runtime import JobError, run_job

    started_here = local_ray.init_ray(address, num_cpus, num_gpus, dashboard=dashboard)  # one cluster start for every command
    try:
        summary = run_job(spec, progress=progress)
    except (JobError, SpecError, FileNotFoundError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    finally:
        if started_here:
            ray.shutdown()
    data = summary.to_dict()
    ok, failed = summary.clips_ok, summary.clips_failed
    if summary.shards_skipped:  # a rerun: the skipped shards' clips count too (the output's state)
        ok, failed = output_clip_counts(summary.output) or (ok, failed)
        data.update(output_clips_ok=ok, output_clips_failed=failed)
    code = job_exit_code(ok, failed, summary.shards_quarantined, allowance)
    reasons = failed_clip_reasons(summary.output) if failed else []
    if as_json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(summary_lines(data, code, kind=getattr(spec, "kind", "reconstruct"), reasons=reasons)))
    for line in failure_lines(data, code, reasons):
        print(line, file=sys.stderr)
    return code
