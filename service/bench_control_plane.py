"""`egomono4d bench control-plane`: what one driver costs per clip, and how many clips/s it can feed.

Prints figures; asserts nothing. Three measurements, each stated for what it is:

(1) decisions: the scheduler (`service.runtime.scheduler`) drives a zero-latency simulated
    cluster — R stand-in replicas spread over simulated nodes, every action completing at once —
    over S shards × C clips. Reported: scheduler CPU-ms per clip and the Ray calls per clip the
    driver makes for those actions (`RAY_CALLS`, the driver's own submit/get pattern).
(2) Ray's price per call on this machine: driver CPU-µs of an actor-method submit, and of the
    `ray.wait` + `ray.get` that collect it, on no-op actors (a local cluster).
(3) a real job on the local cluster through the real driver: zero-latency stand-in replicas, tiny
    clips; driver CPU-ms per clip (process time) and Ray calls per clip counted by the driver.

clips/s one driver loop sustains = 1000 / (decisions + calls × price) per clip. If that is below the
goal (1,000 replicas × 100 frames/s ÷ 40 frames = 2,500 clips/s), the table also shows hierarchical
dispatch: per-node feeders (one per `--replicas-per-feeder` replicas) each run this loop for their
shards; the top driver only hands out shards (`SHARD_CALLS` calls per shard), so the total is
min(feeders × one loop, top driver's shards/s × clips per shard).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

# Ray calls the driver makes per scheduler action (service/runtime/driver.py `_execute`/`_poll`)
RAY_CALLS = {
    "ListShard": 4,  # list_task + committer.begin + new/idle committer + get(listing)
    "Prepare": 2,  # prepare_task + get(status)
    "InferCall": 1,  # replica.infer (num_returns = clips)
    "InferClip": 3,  # finish_task + committer.add + get(ack)
    "Commit": 2,  # committer.commit + get(manifest)
    "Loop": 1,  # one ray.wait per driver loop
}
SHARD_CALLS = 4  # hierarchical: the top driver's calls per shard (hand out, get summary, begin/commit bookkeeping)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--replicas", type=int, nargs="*", default=[1, 8, 64])
    parser.add_argument("--shards", type=int, default=64)
    parser.add_argument("--clips-per-shard", type=int, default=64)
    parser.add_argument("--windows-per-clip", type=int, default=13, help="40 frames, windows of 4 overlapping 1")
    parser.add_argument("--batch-windows", type=int, default=16)
    parser.add_argument("--nodes", type=int, default=8, help="simulated nodes the replicas are spread over")
    parser.add_argument("--replicas-per-feeder", type=int, default=8)
    parser.add_argument("--calls", type=int, default=2000, help="no-op actor calls timed in (2)")
    parser.add_argument("--real-clips", type=int, default=48, help="clips of the real job in (3); 0 skips it")
    parser.add_argument("--real-replicas", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--num-cpus", type=int, default=2)
    parser.add_argument("--json", default=None)


def simulate(replicas: int, shards: int, clips_per_shard: int, windows: int, batch_windows: int,
             nodes: int) -> dict:
    """(1): the scheduler over a zero-latency cluster; CPU-ms of decisions and Ray calls per clip."""
    from service.runtime import scheduler as sch

    cfg = sch.SchedulerConfig(max_shards_in_flight=max(2, replicas // 4), max_clips_in_flight=max(8, 4 * replicas),
                              batch_windows=batch_windows, calls_per_replica=2)
    s = sch.Scheduler(cfg)
    for i in range(shards):
        s.add_shard(f"s{i}", f"/in/s{i}.tar")
    for r in range(replicas):
        s.add_replica((r % max(1, nodes), r), ready=True)  # (node, replica): spread over simulated nodes
    listing = {f"s{i}": [f"s{i}-{j}" for j in range(clips_per_shard)] for i in range(shards)}
    calls = 0
    loops = 0
    t0 = time.process_time()
    while not s.done:
        loops += 1
        calls += RAY_CALLS["Loop"]
        for a in s.step():
            if isinstance(a, sch.ListShard):
                calls += RAY_CALLS["ListShard"]
                s.listed(a.shard, listing[a.shard.id])
            elif isinstance(a, sch.Prepare):
                calls += RAY_CALLS["Prepare"]
                s.prepared(a.clip, windows)
            elif isinstance(a, sch.Infer):
                calls += RAY_CALLS["InferCall"] + RAY_CALLS["InferClip"] * len(a.clips)
                s.call_done(a.replica)
                for c in a.clips:
                    s.acked(c, ok=True)
            elif isinstance(a, sch.Commit):
                calls += RAY_CALLS["Commit"]
                s.committed(a.shard)
    cpu = time.process_time() - t0
    clips = shards * clips_per_shard
    return {"replicas": replicas, "clips": clips, "decision_ms_per_clip": 1000 * cpu / clips,
            "ray_calls_per_clip": calls / clips, "loops": loops}


def ray_call_price(calls: int) -> dict:
    """(2): driver CPU-µs per actor submit and per collected result (ray.wait + ray.get), no-op actors."""
    import ray

    @ray.remote(num_cpus=0)
    class Noop:
        def f(self, *_):
            return 0

    actors = [Noop.remote() for _ in range(2)]
    ray.get([a.f.remote() for a in actors])
    t0 = time.process_time()
    refs = [actors[i % 2].f.remote() for i in range(calls)]
    submit = time.process_time() - t0
    t0 = time.process_time()
    pending = refs
    while pending:
        ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.05)
        ray.get(ready)
    collect = time.process_time() - t0
    for a in actors:
        ray.kill(a)
    return {"submit_us": 1e6 * submit / calls, "collect_us": 1e6 * collect / calls,
            "per_call_us": 1e6 * (submit + collect) / calls}


def real_job(replicas: int, clips: int, workdir: str) -> dict:
    """(3): the real driver on the local cluster, zero-latency stand-in, tiny clips."""
    from jobs.spec import load_spec
    from service.bench import make_shards
    from service.runtime import WarmPool, run_job

    per_shard = 8
    shards = make_shards(Path(workdir) / f"cp-shards-{clips}", max(1, clips // per_shard), per_shard, 4, 16, 24)
    spec = load_spec({
        "inputs": {"shards": [shards]},
        "output": {"url": os.path.join(workdir, f"cp-out-{replicas}-{time.time_ns()}")},
        "model": {"name": "stand_in", "stand_in_latency_s": 0.0, "batch_windows": 16},
        "flow": {"name": "none"}, "tracks": {"enabled": False},
        "windows": {"size": 2, "overlap": 1},
        "resolution": {"height": 16, "width": 24, "resize": "none"},
        "limits": {"min_side": 16},
        "resources": {"model_replicas": replicas, "cpus_per_replica": 0, "cpus_per_decode": 0.25,
                      "cpus_per_finish": 0.25, "max_clips_in_flight": 32, "max_shards_in_flight": 4},
    })
    pool = WarmPool()
    seen: dict = {}
    try:
        pool.warm(spec)
        t0, c0 = time.perf_counter(), time.process_time()
        summary = run_job(spec, warm_pool=pool, on_event=lambda kind, info: seen.update(
            calls=dict(info["driver"].ray_calls)) if kind == "done" else None)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    finally:
        pool.shutdown()
    n = max(1, summary.clips_ok + summary.clips_failed)
    return {"replicas": replicas, "clips": n, "driver_cpu_ms_per_clip": 1000 * cpu / n,
            "ray_calls_per_clip": sum(seen.get("calls", {}).values()) / n, "clips_per_s_wall": n / wall,
            "calls": seen.get("calls", {})}


def run(args: argparse.Namespace) -> int:
    import tempfile

    import ray

    figures: dict = {"simulated": [], "ray": None, "real": []}
    print("(1) decisions on a zero-latency simulated cluster "
          f"({args.shards} shards x {args.clips_per_shard} clips, {args.windows_per_clip} windows/clip, "
          f"{args.nodes} nodes)")
    for r in args.replicas:
        sim = simulate(r, args.shards, args.clips_per_shard, args.windows_per_clip, args.batch_windows, args.nodes)
        figures["simulated"].append(sim)
        print(f"    {r:4d} replicas: {sim['decision_ms_per_clip']:.4f} CPU-ms/clip of decisions, "
              f"{sim['ray_calls_per_clip']:.2f} Ray calls/clip")
    own = not ray.is_initialized()
    if own:
        ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        price = ray_call_price(args.calls)
        figures["ray"] = price
        print(f"(2) Ray on this machine: submit {price['submit_us']:.0f} us, collect {price['collect_us']:.0f} us "
              f"-> {price['per_call_us']:.0f} driver CPU-us per call (load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
        if args.real_clips:
            with tempfile.TemporaryDirectory() as tmp:
                for r in args.real_replicas:
                    real = real_job(r, args.real_clips, tmp)
                    figures["real"].append(real)
                    print(f"(3) real driver, {r} zero-latency replica(s), {real['clips']} clips: "
                          f"{real['driver_cpu_ms_per_clip']:.2f} driver CPU-ms/clip, "
                          f"{real['ray_calls_per_clip']:.2f} Ray calls/clip, {real['clips_per_s_wall']:.1f} clips/s "
                          f"wall on this machine; calls {real['calls']}")
    finally:
        if own:
            ray.shutdown()
    goal = 1000 * 100 / 40
    per_call_ms = figures["ray"]["per_call_us"] / 1000
    print(f"\nclips/s one driver sustains (goal {goal:.0f} clips/s = 1,000 replicas x 100 frames/s / 40 frames):")
    print("    replicas | CPU-ms/clip (decisions + calls x price) | single loop clips/s | hierarchical clips/s "
          f"(1 feeder per {args.replicas_per_feeder} replicas)")
    curve = []
    for sim in figures["simulated"]:
        ms = sim["decision_ms_per_clip"] + sim["ray_calls_per_clip"] * per_call_ms
        single = 1000 / ms
        feeders = max(1, -(-sim["replicas"] // args.replicas_per_feeder))
        top = 1000 / (SHARD_CALLS * per_call_ms) * args.clips_per_shard  # clips/s the top driver hands out
        hier = min(feeders * single, top)
        curve.append({"replicas": sim["replicas"], "cpu_ms_per_clip": ms, "single_loop": single,
                      "feeders": feeders, "hierarchical": hier})
        print(f"    {sim['replicas']:8d} | {ms:10.3f} | {single:10.0f} | {hier:10.0f} ({feeders} feeders)")
    figures["curve"] = curve
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
