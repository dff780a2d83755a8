"""`egomono4d run SPEC`: run a reconstruct job on a local Ray cluster (or `--address` an existing one).

Exit codes: 0 all shards committed; 1 some shard was quarantined; 2 the job cannot run (bad spec or
inputs, an unwritable output, a plan the cluster cannot schedule, an output of another spec): one
line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys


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
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--dashboard", action="store_true", help="start the Ray dashboard (127.0.0.1) locally")


def parse_overrides(items: list[str]) -> dict:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def run(args: argparse.Namespace) -> int:
    from jobs.spec import SpecError, load_spec

    try:
        overrides = parse_overrides(args.set)
        if args.output:
            overrides["output.url"] = args.output
        spec = load_spec(args.spec, overrides)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        return dry_run_command(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                               manifest=args.cluster_manifest)
    return run_spec(spec, address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                    progress=not args.no_progress, dashboard=args.dashboard)


def dry_run_command(spec, *, address=None, num_cpus=None, num_gpus=None, manifest=None) -> int:
    """Inputs, the plan's resource demands against the cluster (`--address`, else this machine) and
    the output's writability; an impossible plan or an unwritable output exits 2 with the numbers."""
    from jobs.spec import SpecError
    from service.runtime.plan import check_feasibility, check_output_writable, cluster_of_ray, dry_run, local_cluster

    try:
        report = dry_run(spec)
    except (FileNotFoundError, SpecError, ValueError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    if manifest:
        from service.kuberay import cluster_of_manifest

        cluster = cluster_of_manifest(manifest)
    elif address:
        import ray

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
    return 0 if not report.unreadable and not report.failed_clips else 1


def _one_line(exc: BaseException) -> str:
    return " ".join(ln.strip() for ln in str(exc).splitlines() if ln.strip())


def run_spec(spec, *, address=None, num_cpus=None, num_gpus=None, progress=True, dashboard=False) -> int:
    import ray

    from jobs.spec import SpecError
    from service.runtime import JobError, run_job
    from service.runtime.cluster import init_ray

    started_here = init_ray(address, num_cpus, num_gpus, dashboard=dashboard)  # one cluster start for every command
    try:
        summary = run_job(spec, progress=progress)
    except (JobError, SpecError, FileNotFoundError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    finally:
        if started_here:
            ray.shutdown()
    print(json.dumps(summary.to_dict(), indent=2))
    if summary.shards_quarantined:
        print(f"{summary.shards_quarantined} shard(s) quarantined: see {summary.output}/quarantine/", file=sys.stderr)
        return 1
    return 0
