"""The plan of a job against a cluster: each stage's resource demands, replica placement, and the problems
(`check_feasibility`) that would make it wait forever; the output's writability. Ray-free except
`cluster_of_ray`. The dry run that uses it (inputs, clips, preflight): `service.runtime.dry_run`."""

from __future__ import annotations

from jobs.spec import ReconstructJob
from service.runtime.kinds import correspond_on_replica

# ----------------------------------------------------------------------------- feasibility

Cluster = dict[str, dict[str, float]]  # node name -> {"CPU": 4, "GPU": 1, "memory": bytes, "<custom>": n}


def _clean(d: dict[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in d.items() if v}


def stage_demands(spec: ReconstructJob) -> dict[str, dict[str, float]]:
    """Ray resources of one unit of each stage: {"replica": ..., "prepare": ..., "finish": ...}.
    `prepare` = decode, fused with correspondence unless that runs on the replica (flow on a GPU)."""
    r = spec.resources
    on_replica = correspond_on_replica(spec)
    prepare = {"CPU": r.cpus_per_decode if on_replica else max(r.cpus_per_decode, r.cpus_per_correspond)}
    if not on_replica and spec.flow.device == "cuda":
        prepare["GPU"] = r.gpus_per_correspond or 0.0
    return {
        "replica": _clean({"CPU": r.cpus_per_replica, "GPU": r.gpus_per_replica, **r.replica_resources}),
        "prepare": _clean(prepare),
        "finish": _clean({"CPU": r.cpus_per_finish}),
    }


def _fits(free: dict[str, float], demand: dict[str, float]) -> bool:
    return all(free.get(k, 0.0) + 1e-9 >= v for k, v in demand.items())


def _take(free: dict[str, float], demand: dict[str, float]) -> None:
    for k, v in demand.items():
        free[k] = free.get(k, 0.0) - v


def _fmt(d: dict[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:g}" for k, v in sorted(d.items())) + "}"


def place_replicas(spec: ReconstructJob, cluster: Cluster, want: int | None = None) -> tuple[int, Cluster]:
    """Place up to `want` replicas (default: the spec's count; `auto`: as many as fit) first-fit, never
    taking the last room a prepare or finish task needs; returns (placed, free resources per node)."""
    d = stage_demands(spec)
    free = {n: dict(res) for n, res in cluster.items()}
    auto = spec.resources.model_replicas == "auto"
    cap = spec.resources.max_replicas_auto if auto else spec.resources.model_replicas
    if auto and not d["replica"]:
        cap = min(cap, len(cluster))  # replicas that need nothing: one per node
    want = cap if want is None else want
    placed = 0
    for _ in range(want):
        for name in free:
            if not _fits(free[name], d["replica"]):
                continue
            trial = {n: dict(v) for n, v in free.items()}
            _take(trial[name], d["replica"])
            if all(any(_fits(f, d[k]) for f in trial.values()) for k in ("prepare", "finish")):
                free = trial
                placed += 1
                break
        else:
            break
    return placed, free


def check_feasibility(spec: ReconstructJob, cluster: Cluster) -> list[str]:
    """Problems (empty: feasible) of running `spec` on `cluster` ({node: {resource: amount}}, e.g. a
    KubeRay manifest's groups at their max size, or `cluster_of_ray()`): every replica must be
    placeable and, beside the placed replicas, every task kind must still fit on some node — else
    the job could wait forever. Messages carry the numbers."""
    d = stage_demands(spec)
    problems: list[str] = []
    totals: dict[str, float] = {}
    for res in cluster.values():
        for k, v in res.items():
            totals[k] = totals.get(k, 0.0) + float(v)
    if not cluster:
        return ["the cluster has no nodes"]
    for kind in ("prepare", "finish"):
        if not any(_fits(res, d[kind]) for res in cluster.values()):
            problems.append(f"{kind} tasks need {_fmt(d[kind])} each, but no node has that much "
                            f"(largest node: {_fmt(max(cluster.values(), key=lambda r: sum(r.values())))})")
    if not any(_fits(res, d["replica"]) for res in cluster.values()):
        problems.append(f"a model replica needs {_fmt(d['replica'])}, but no node offers it "
                        f"(cluster totals {_fmt({k: totals.get(k, 0) for k in d['replica']})})")
        return problems
    placed, _ = place_replicas(spec, cluster)
    n = spec.resources.model_replicas
    if placed == 0:
        problems.append(f"a model replica {_fmt(d['replica'])} leaves no room for the prepare {_fmt(d['prepare'])} "
                        f"or finish {_fmt(d['finish'])} tasks on any node: the job would wait forever — lower "
                        f"resources.cpus_per_replica (0 for a replica that only waits on a GPU or a stand-in) or "
                        f"give the cluster more CPUs (`--num-cpus` locally, larger nodes on a cluster)")
    elif n != "auto" and placed < n:
        need = {k: v * n for k, v in d["replica"].items()}
        problems.append(f"resources.model_replicas={n} x {_fmt(d['replica'])} need {_fmt(need)} (plus room for "
                        f"prepare {_fmt(d['prepare'])} and finish {_fmt(d['finish'])} tasks); the cluster has "
                        f"{_fmt({k: totals.get(k, 0) for k in need})}: only {placed} replica(s) fit")
    return problems


def cluster_of_ray() -> Cluster:
    """The connected Ray cluster's alive nodes and their total resources."""
    import ray

    out: Cluster = {}
    for node in ray.nodes():
        if node.get("Alive"):
            res = {k: float(v) for k, v in node.get("Resources", {}).items() if not k.startswith("node:")}
            out[f"{node.get('NodeManagerAddress', '?')}/{node['NodeID'][:8]}"] = res
    return out


def local_cluster(num_cpus: int | None = None, num_gpus: int | None = None) -> Cluster:
    """The cluster `egomono4d run` would start on this machine (no Ray started)."""
    import os

    return {"local": _clean({"CPU": float(num_cpus or os.cpu_count() or 1), "GPU": float(num_gpus or 0)})}


def check_output_writable(url: str) -> str | None:
    """None if `url` can be an output root, else the one-line reason (the sink's own check:
    `egomono4d.commit.check_writable`; a dry run creates nothing locally)."""
    from egomono4d.commit import OutputNotWritableError, check_writable

    try:
        check_writable(url)
    except OutputNotWritableError as exc:
        return str(exc)
    return None
