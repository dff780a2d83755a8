"""`egomono4d bench control-plane`: what dispatch costs per clip, single driver loop vs hierarchical.

Prints figures; asserts nothing. Every figure says whether it is MEASURED on this machine or COMPOSED
from measured per-level costs (2 cores cannot host 64 real feeders, nor 1,000 replicas):

(1) decisions (measured): the Ray-free scheduler (`service.runtime.scheduler`) alone over a
    zero-latency simulated cluster of R replicas: CPU-ms per clip of its decisions (no Ray at all).
(2) Ray's price per call (measured): driver CPU-µs of a no-op actor submit and of collecting it.
(3) single loop, real code (measured): the real driver on the local cluster, zero-latency stand-in
    replicas, the stated workload's shape (40-frame clips = 13 windows of 4 overlapping 1, 64-clip shards;
    small 16×24 frames, the control plane never touches pixels); for R replicas: the driver PROCESS's
    whole CPU time per clip (`time.process_time()` around `run_job`: every thread, Ray's background
    threads included — the figure a saturated driver pays), the driver loop's CPU-ms per clip — "busy" = process CPU of
    the loop turns that decided, submitted or collected something (`JobSummary.driver_busy_cpu_s`: what
    a saturated loop pays per clip; on this loaded 2-core machine the loop mostly waits for workers, and
    its idle turns are reported apart as "all") —, Ray calls per clip (counted by the driver), clips/s
    wall on this machine, and the clips/s that loop sustains = 1000 / busy CPU-ms per clip.
    R replicas are R replica entries of the scheduler (R calls x `calls_per_replica` in flight); above 8
    they are served by 8 replica processes (several handles per process: the driver's cost is per call,
    not per process; 64 processes do not fit in this machine's memory).
(4) hierarchical, real code (measured): the same job with `replicas_per_feeder` set so it runs F
    feeders (actors): each feeder's loop CPU-ms (busy / all, as in (3)) and Ray calls per clip, and the
    TOP driver's loop CPU-ms and Ray calls per shard (it lists, hands out, collects records; no per-clip
    call; its busy turns include every feeder's `exchange` answer, idle ones too).
(4b) the top driver at rest (measured): the same F feeders and replicas, up and nearly idle (F one-clip shards
    whose stand-in takes `--idle-latency-s` per window): the top process's CPU-ms per second of wall (its
    wait turns, the feeders' `exchange` long-polls, Ray's threads). The top's whole process CPU in (4) is
    this rate x wall + a cost per shard: the per-shard cost is (4)'s CPU minus rate x (4)'s wall. On this
    machine (4)'s wall is long (the workers decode and finish on 2 cores), so charging (4)'s whole CPU per
    shard — what the previous version of this bench did — prices the top's waiting as if it were work.
(5) the curve (composed): total clips/s = min(F x 1000 / feeder CPU-ms per clip,
    (1000 - F x the rest rate per feeder) / top CPU-ms per shard x clips per shard), for F feeders at the
    measured per-level costs (the rest rate measured with (4)'s feeders, scaled per feeder). Printed beside
    it: the previous, pessimistic composition (the whole process CPU of (4) per shard).
Goal: 1,000 replicas x 100 frames/s / 40 frames = 2,500 clips/s.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from jobs.spec import load_spec
from service.bench.pipeline import make_shards
from service.runtime import WarmPool, run_job
from service.runtime import scheduler as sch
from service.runtime.pool import new_replica, replica_key

GOAL = 1000 * 100 / 40


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--replicas", type=int, nargs="*", default=[1, 8, 64])
    parser.add_argument("--sim-replicas", type=int, nargs="*", default=[1, 8, 64, 1000])
    parser.add_argument("--shards", type=int, default=64, help="(1): simulated shards")
    parser.add_argument("--clips-per-shard", type=int, default=64, help="(1) and (5): clips per shard")
    parser.add_argument("--windows-per-clip", type=int, default=13, help="40 frames, windows of 4 overlapping 1")
    parser.add_argument("--batch-windows", type=int, default=16)
    parser.add_argument("--calls", type=int, default=2000, help="no-op actor calls timed in (2)")
    parser.add_argument("--real-shards", type=int, default=4, help="(3)/(4): shards of the real job")
    parser.add_argument("--real-clips-per-shard", type=int, default=64)
    parser.add_argument("--real-frames", type=int, default=40, help="(3)/(4): frames per clip (13 windows of 4)")
    parser.add_argument("--feeders", type=int, default=os.cpu_count() or 2,
                        help="(4): feeders of the hierarchical run (default: one per core of this machine)")
    parser.add_argument("--replica-processes", type=int, default=8, help="(3)/(4): processes serving R replicas")
    parser.add_argument("--curve-feeders", type=int, nargs="*", default=[1, 2, 8, 16, 32, 64])
    parser.add_argument("--idle-latency-s", type=float, default=20.0,
                        help="(4b): the stand-in's seconds per window while the top driver is measured at rest")
    parser.add_argument("--num-cpus", type=int, default=2)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--json", default=None)


def _load() -> str:
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def simulate(replicas: int, shards: int, clips_per_shard: int, windows: int, batch_windows: int) -> dict:
    """(1): the scheduler's decisions over a zero-latency cluster (every action completes at once)."""
    cfg = sch.SchedulerConfig(max_shards_in_flight=max(2, replicas // 4), max_clips_in_flight=max(8, 4 * replicas),
                              batch_windows=batch_windows, calls_per_replica=2)
    s = sch.Scheduler(cfg)
    for i in range(shards):
        s.add_shard(f"s{i}", f"/in/s{i}.tar")
    for r in range(replicas):
        s.add_replica(r, ready=True)
    listing = {f"s{i}": [f"s{i}-{j}" for j in range(clips_per_shard)] for i in range(shards)}
    t0 = time.process_time()
    while not s.done:
        for a in s.step():
            if isinstance(a, sch.ListShard):
                s.listed(a.shard, listing[a.shard.id])
            elif isinstance(a, sch.Prepare):
                s.prepared(a.clip, windows)
            elif isinstance(a, sch.Infer):
                s.call_done(a.replica)
                for c in a.clips:
                    s.acked(c, ok=True)
            elif isinstance(a, sch.Commit):
                s.committed(a.shard)
    cpu = time.process_time() - t0
    return {"replicas": replicas, "decision_ms_per_clip": 1000 * cpu / (shards * clips_per_shard)}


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


def _spec(shards: str, out: str, replicas: int, replicas_per_feeder: int, latency_s: float = 0.0):
    return load_spec({
        "inputs": {"shards": [shards]},
        "output": {"url": out},
        "model": {"name": "stand_in", "stand_in_latency_s": latency_s, "batch_windows": 16},
        "flow": {"name": "none"}, "tracks": {"enabled": False},
        "windows": {"size": 4, "overlap": 1},
        "resolution": {"height": 16, "width": 24, "resize": "none"},
        "limits": {"min_side": 16},
        "resources": {"model_replicas": replicas, "cpus_per_replica": 0, "cpus_per_decode": 0.25,
                      "cpus_per_finish": 0.25, "max_clips_in_flight": max(32, 4 * replicas),
                      "max_shards_in_flight": 2, "replicas_per_feeder": replicas_per_feeder},
    })


def _timed_job(spec, replicas: int, processes: int):
    """`run_job(spec)` over a warm pool of R replica entries served by at most `processes` replica processes:
    (JobSummary, wall s, the driver process's CPU s over the job, every thread)."""
    pool = WarmPool()
    procs = [new_replica(spec, i + 1) for i in range(min(replicas, processes))]
    pool._idle[replica_key(spec)] = [procs[i % len(procs)] for i in range(replicas)]  # R entries, few processes
    try:
        pool.warm(spec, count=replicas)
        t0, c0 = time.perf_counter(), time.process_time()
        summary = run_job(spec, warm_pool=pool)
        return summary, time.perf_counter() - t0, time.process_time() - c0
    finally:
        pool.shutdown()


def real_job(replicas: int, feeders: int, args, workdir: str) -> dict:
    """(3) feeders == 1 / (4) feeders > 1: the real driver on the local cluster, zero-latency stand-in."""
    shards = make_shards(Path(workdir) / f"cp-shards-{args.real_frames}", args.real_shards, args.real_clips_per_shard,
                         args.real_frames, 16, 24)
    per_feeder = replicas if feeders <= 1 else -(-replicas // feeders)
    spec = _spec(shards, os.path.join(workdir, f"cp-out-{replicas}-{feeders}-{time.time_ns()}"), replicas,
                 max(per_feeder, 1) if feeders > 1 else 4096)
    summary, wall, process_cpu = _timed_job(spec, replicas, args.replica_processes)
    n = max(1, summary.clips_ok + summary.clips_failed)
    out = {"replicas": replicas, "feeders": len(summary.feeders) or 1, "dispatch": summary.dispatch, "clips": n,
           "shards": summary.shards_committed, "wall_s": wall, "clips_per_s_wall": n / wall,
           "load": os.getloadavg()[0], "process_cpu_ms_per_clip": 1000 * process_cpu / n,
           "process_cpu_ms_per_shard": 1000 * process_cpu / max(1, summary.shards_committed)}
    calls = summary.ray_calls

    def submits(c: dict) -> int:  # calls that start work (not the loop's wait/get, which scale with turns)
        return sum(v for k, v in c.items() if k not in ("wait", "get"))
    if summary.dispatch == "single":
        out.update(loop_cpu_ms_per_clip=1000 * summary.driver_busy_cpu_s / n,
                   loop_all_cpu_ms_per_clip=1000 * summary.driver_cpu_s / n,
                   ray_calls_per_clip=sum(calls.values()) / n, submits_per_clip=submits(calls) / n, calls=calls)
    else:
        fs = [f for f in summary.feeders if f.get("clips")]
        fclips = sum(f["clips"] for f in fs) or 1
        fcalls: dict = {}
        for f in fs:
            for k, v in f.get("ray_calls", {}).items():
                fcalls[k] = fcalls.get(k, 0) + v
        out.update(feeder_loop_cpu_ms_per_clip=1000 * sum(f["busy_cpu_s"] for f in fs) / fclips,
                   feeder_all_cpu_ms_per_clip=1000 * sum(f["loop_cpu_s"] for f in fs) / fclips,
                   feeder_ray_calls_per_clip=sum(fcalls.values()) / fclips, feeder_calls=fcalls,
                   feeder_submits_per_clip=submits(fcalls) / fclips,
                   top_cpu_ms_per_shard=1000 * summary.driver_busy_cpu_s / max(1, summary.shards_committed),
                   top_all_cpu_ms_per_shard=1000 * summary.driver_cpu_s / max(1, summary.shards_committed),
                   top_ray_calls_per_shard=sum(calls.values()) / max(1, summary.shards_committed),
                   top_exchanges_per_s=calls.get("exchange", 0) / max(1e-9, wall), top_calls=calls,
                   top_us_per_empty_exchange=1e6 * summary.exchange_poll.get("cpu_s", 0.0)
                   / max(1, summary.exchange_poll.get("empty_exchanges", 0)),
                   clips_per_feeder=[f["clips"] for f in fs])
    return out


def top_at_rest(replicas: int, feeders: int, args, workdir: str) -> dict:
    """(4b): the top driver's process CPU per wall second while `feeders` feeders (and their replicas) are up
    and almost idle: one 4-frame clip (one window) per feeder, `args.idle_latency_s` per window. Job start and
    teardown (feeders, listing) are inside the figure: it is an upper bound of the rate at rest."""
    shards = make_shards(Path(workdir) / "cp-rest-shards", feeders, 1, 4, 16, 24)
    spec = _spec(shards, os.path.join(workdir, f"cp-rest-{time.time_ns()}"), replicas,
                 max(1, -(-replicas // feeders)), latency_s=args.idle_latency_s)
    summary, wall, cpu = _timed_job(spec, replicas, args.replica_processes)
    return {"feeders": len(summary.feeders), "wall_s": wall, "cpu_ms_per_s": 1000 * cpu / wall,
            "waits_per_s": summary.ray_calls.get("wait", 0) / wall,
            "exchanges_per_s": summary.ray_calls.get("exchange", 0) / wall, "load": os.getloadavg()[0]}


def run(args: argparse.Namespace) -> int:
    import tempfile

    import ray

    figures: dict = {"load_start": os.getloadavg()[0], "simulated": [], "ray": None, "single": [], "hier": []}
    print(f"(1) decisions alone (MEASURED, no Ray): {args.shards} shards x {args.clips_per_shard} clips, "
          f"{args.windows_per_clip} windows/clip, batches of {args.batch_windows} windows")
    for r in args.sim_replicas:
        sim = simulate(r, args.shards, args.clips_per_shard, args.windows_per_clip, args.batch_windows)
        figures["simulated"].append(sim)
        print(f"    {r:5d} replicas in one loop: {sim['decision_ms_per_clip']:.4f} CPU-ms/clip of decisions")
    own = not ray.is_initialized()
    if own:
        ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        price = ray_call_price(args.calls)
        figures["ray"] = price
        print(f"(2) Ray's price (MEASURED): submit {price['submit_us']:.0f} us + collect {price['collect_us']:.0f} us "
              f"= {price['per_call_us']:.0f} driver CPU-us per call ({_load()})")
        if not args.skip_real:
            with tempfile.TemporaryDirectory() as tmp:
                for r in args.replicas:
                    one = real_job(r, 1, args, tmp)
                    figures["single"].append(one)
                    print(f"(3) single loop (MEASURED), {r} replica(s), {one['clips']} clips of {args.real_frames} "
                          f"frames in {args.real_clips_per_shard}-clip shards: driver process "
                          f"{one['process_cpu_ms_per_clip']:.3f} CPU-ms/clip (all threads) -> sustains "
                          f"{1000 / one['process_cpu_ms_per_clip']:.0f} clips/s; loop "
                          f"{one['loop_cpu_ms_per_clip']:.3f} CPU-ms/clip busy "
                          f"({one['loop_all_cpu_ms_per_clip']:.2f} all), {one['ray_calls_per_clip']:.2f} Ray "
                          f"calls/clip ({one['submits_per_clip']:.2f} submits + wait/get per turn) -> sustains {1000 / one['loop_cpu_ms_per_clip']:.0f} clips/s; wall here "
                          f"{one['clips_per_s_wall']:.1f} clips/s (load {one['load']:.1f}); calls {one['calls']}",
                          flush=True)
                for r in args.replicas:
                    if r < args.feeders:
                        continue
                    h = real_job(r, args.feeders, args, tmp)
                    figures["hier"].append(h)
                    print(f"(4) hierarchical (MEASURED), {r} replicas over {h['feeders']} feeders, {h['clips']} clips "
                          f"(per feeder {h['clips_per_feeder']}): feeder loop {h['feeder_loop_cpu_ms_per_clip']:.3f} "
                          f"CPU-ms/clip busy ({h['feeder_all_cpu_ms_per_clip']:.2f} all), "
                          f"{h['feeder_ray_calls_per_clip']:.2f} Ray calls/clip ({h['feeder_submits_per_clip']:.2f} "
                          "submits); top driver process "
                          f"{h['process_cpu_ms_per_shard']:.1f} CPU-ms/shard (all threads; listing included, "
                          f"{args.real_clips_per_shard}-clip shards), loop {h['top_cpu_ms_per_shard']:.2f} CPU-ms/shard busy ({h['top_all_cpu_ms_per_shard']:.1f} all), "
                          f"{h['top_ray_calls_per_shard']:.1f} Ray "
                          f"calls/shard, {h['top_exchanges_per_s']:.1f} exchanges/s (an empty one costs the top "
                          f"{h['top_us_per_empty_exchange']:.0f} CPU-us); wall here "
                          f"{h['clips_per_s_wall']:.1f} clips/s (load {h['load']:.1f}); feeder calls "
                          f"{h['feeder_calls']}, top calls {h['top_calls']}", flush=True)
                if figures["hier"]:
                    last = figures["hier"][-1]
                    rest = top_at_rest(last["replicas"], last["feeders"], args, tmp)
                    figures["rest"] = rest
                    for h in figures["hier"]:
                        h["top_net_cpu_ms_per_shard"] = max(
                            h["top_cpu_ms_per_shard"],  # never below the busy loop turns themselves
                            h["process_cpu_ms_per_shard"] - rest["cpu_ms_per_s"] * h["wall_s"] / max(1, h["shards"]))
                    print(f"(4b) the top driver at rest (MEASURED), {rest['feeders']} feeders up, nearly idle: "
                          f"{rest['cpu_ms_per_s']:.1f} CPU-ms per second of wall (all threads; "
                          f"{rest['waits_per_s']:.1f} waits/s, {rest['exchanges_per_s']:.1f} exchanges/s; "
                          f"load {rest['load']:.1f}) -> (4)'s top process per shard net of its waiting: "
                          + ", ".join(f"{h['replicas']} replicas {h['top_net_cpu_ms_per_shard']:.1f} CPU-ms/shard "
                                      f"(of {h['process_cpu_ms_per_shard']:.1f} whole, over {h['wall_s']:.0f} s wall)"
                                      for h in figures["hier"]), flush=True)
    finally:
        if own:
            ray.shutdown()
    if figures["single"] and figures["hier"]:
        _curve(args, figures)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2, default=str)
    return 0


def _curve(args, figures: dict) -> None:
    per_call_ms = figures["ray"]["per_call_us"] / 1000
    print(f"\n(5) the curve (COMPOSED from the measured per-level costs above; goal {GOAL:.0f} clips/s = "
          f"1,000 replicas x 100 frames/s / 40 frames; {args.clips_per_shard} clips per shard):")
    print("    single loop, MEASURED: " + ", ".join(
        f"{s['replicas']} replicas -> {1000 / s['process_cpu_ms_per_clip']:.0f} clips/s (driver process, all threads; "
        f"{1000 / s['loop_cpu_ms_per_clip']:.0f} by busy loop turns alone)" for s in figures["single"]))
    feeder_ms = max(h["feeder_loop_cpu_ms_per_clip"] for h in figures["hier"])  # worst measured (busy)
    whole_ms = max(h["process_cpu_ms_per_shard"] for h in figures["hier"])  # the top's whole process, all threads
    poll_ms = max(max(h["top_us_per_empty_exchange"] for h in figures["hier"]) / 1000, per_call_ms)
    rest = figures.get("rest")
    if rest:
        top_ms = max(h["top_net_cpu_ms_per_shard"] for h in figures["hier"])
        rest_per_feeder = rest["cpu_ms_per_s"] / max(1, rest["feeders"])  # the whole rate charged to the feeders
        print(f"    per level (worst measured): feeder loop {feeder_ms:.3f} CPU-ms/clip (busy turns; the feeders' "
              f"own processes are not measured whole), top driver process {top_ms:.2f} CPU-ms/shard net of its "
              f"waiting (4b) + {rest_per_feeder:.1f} CPU-ms per second per feeder at rest")
    else:
        top_ms, rest_per_feeder = whole_ms, 2 * poll_ms
    curve = []
    for F in args.curve_feeders:
        feeders_cap = F * 1000 / feeder_ms
        top_cpu_left = max(1e-9, 1000 - F * rest_per_feeder)  # top CPU-ms per s left after F feeders at rest
        top_cap = top_cpu_left / top_ms * args.clips_per_shard
        total = min(feeders_cap, top_cap)
        old_cap = max(1e-9, 1000 - F * 2 * poll_ms) / whole_ms * args.clips_per_shard
        curve.append({"feeders": F, "feeders_cap": feeders_cap, "top_cap": top_cap, "total": total,
                      "top_cap_whole_process_per_shard": old_cap})
        measured = [h for h in figures["hier"] if h["feeders"] == F]
        seen = f"; MEASURED here with {F} feeders: {measured[0]['clips_per_s_wall']:.1f} clips/s wall" if measured else ""
        print(f"    F={F:3d} feeders (COMPOSED): feeders {feeders_cap:8.0f} clips/s, top driver {top_cap:9.0f} clips/s "
              f"-> {total:8.0f} clips/s ({'meets' if total >= GOAL else 'below'} the goal); pessimistic (the top's "
              f"whole process CPU per shard): {min(feeders_cap, old_cap):.0f} clips/s{seen}")
    need = -(-GOAL // (1000 / feeder_ms))
    print(f"    feeders needed for {GOAL:.0f} clips/s at the measured feeder cost: {need:.0f} "
          f"(replicas_per_feeder <= {1000 // max(1, need):.0f} for 1,000 replicas)")
    figures["curve"] = curve


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
