"""`egomono4d bench pipeline`: pipeline efficiency, replica scaling, memory vs shard count, bytes/frame.

Uses a stand-in model of fixed latency per window that uses no CPU (an accelerator's stand-in)
on JPEG-frame shards at 288×384 (procedural frames) with flow (DIS) and 2D/3D tracks ON, so the CPU
stages are decode, correspond (the heaviest), finish (stitch + 3D tracks + dynamic masks) and
encode+commit (`--no-flow` for the old flow-off figures). Prints figures; asserts nothing.

Each measured job runs on warm actors: its model replicas and shard committers are started before
the job (`service.runtime.WarmPool`, as a long-running service keeps them between jobs); task workers
are warmed by one small job first. The job's own wall clock (listing, decode, inference, stitching,
encoding, commits) is the measured window. `--cold` starts the actors inside each measured job.

(a) efficiency = end-to-end frames/s ÷ the stand-in's own frames/s (frames / (windows × latency)),
    at 100 ms per window; and at 20 ms per window against the slowest stage's own throughput,
    each stage measured ALONE (in this process, one clip after another, nothing else running:
    decode, correspond, finish, encode+commit; frames/s per CPU × n_cpus), not from the same
    contended run. "steady state" = the middle half of the clips: those finished between the n//4-th and
    the (n-1-n//4)-th clip event, over that time (from the first clip instead, a first clip that finished
    late let the clips pipelined behind it arrive in a burst: 1.08x the stand-in's own rate was printed).
(b) 2 replicas vs 1 at 100 ms per window.
(c) peak RSS of the driver and all Ray worker processes for 10 vs 100 (small) shards.
(d) output bytes per frame (frames + tracks3d + clips files) at 288×384 without points, on rendered
    synthetic RGB-D clips through the provided-depth path (real depth/confidence/mask content).
(e) the CPU stages on real geometry: rendered RGB-D clips (provided depth and K, so the refinement
    matches real surfaces, not the stand-in's planes), all stages on (DIS fast flow, flow-chain tracks,
    refinement, 3D tracks, dynamic masks), one thread: CPU ms per frame of each stage (process CPU time,
    `stage_throughput` with the process clock) at each `--stage-hw` size. With `--baseline-tree DIR` (a
    checkout of an earlier commit, e.g. `git worktree add /tmp/base 8ad2807`) the same clips are measured
    by the same script in a subprocess on each tree, interleaved (baseline, this tree, per size), so before
    and after come from one run on one machine; each subprocess's peak RSS is printed too. Several
    `--stage-frames` values measure each size at each clip length (cost and memory against length).
    `--stages-only`: only (e).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from egomono4d.commit import ShardOutputWriter
from egomono4d.geometry import plan_windows
from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, open_output
from egomono4d.io.shard_codec import list_shard
from egomono4d.synthetic import SceneConfig, render_clip
from jobs.spec import load_spec
from service.reconstruct import stages
from service.reconstruct.predictors import SerializedPredictor, get_predictor
from service.runtime import WarmPool, run_job


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=int, default=4, help="shards per efficiency run")
    parser.add_argument("--clips-per-shard", type=int, default=3)
    parser.add_argument("--frames", type=int, default=40, help="frames per clip")
    parser.add_argument("--height", type=int, default=288)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--num-cpus", type=int, default=2)
    parser.add_argument("--scaling-hw", type=int, nargs=2, default=(96, 128), metavar=("H", "W"),
                        help="(b) is also measured at this CPU-light resolution")
    parser.add_argument("--memory-shards", type=int, nargs=2, default=(10, 100), metavar=("FEW", "MANY"))
    parser.add_argument("--skip", nargs="*", default=[], choices=["a", "b", "c", "d", "e"], help="figures to skip")
    parser.add_argument("--workdir", default=None, help="where shards/outputs go (default: a temp dir)")
    parser.add_argument("--json", default=None, help="also write the figures as JSON here")
    parser.add_argument("--no-flow", action="store_true", help="flow and tracks off (CPU stages: decode, finish)")
    parser.add_argument("--stage-hw", type=int, nargs="+", default=[288, 384, 96, 128], metavar="H W",
                        help="(e) sizes, as H W pairs")
    parser.add_argument("--stage-frames", type=int, nargs="+", default=[24],
                        help="(e) frames per RGB-D clip; several values: each size at each length (cost vs length)")
    parser.add_argument("--stage-clips", type=int, default=2, help="(e) clips per size")
    parser.add_argument("--baseline-tree", default=None,
                        help="(e) also measure this checkout of an earlier commit (before/after in one run)")
    parser.add_argument("--stages-only", action="store_true", help="only (e): no Ray job")
    parser.add_argument("--cold", action="store_true",
                        help="start the model replicas inside each measured job (default: warm replicas from a "
                             "WarmPool, started before the measured window, as a long-running service keeps them)")


def _frames(T: int, H: int, W: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.zeros((H, W, 3), np.float32)
    for _ in range(6):
        fx, fy, ph = rng.uniform(0.01, 0.08), rng.uniform(0.01, 0.08), rng.uniform(0, 6.3, 3)
        for c in range(3):
            base[..., c] += np.sin(fx * xx + fy * yy + ph[c])
    base = (base - base.min()) / (np.ptp(base) + 1e-6) * 255
    return np.stack([np.roll(base, 2 * t, axis=1) for t in range(T)]).astype(np.uint8)


def make_shards(folder: Path, num_shards: int, clips_per_shard: int, T: int, H: int, W: int) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    frames = _frames(T, H, W, 0)
    K = np.array([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1.0]])
    for s in range(num_shards):
        path = folder / f"bench-{s:06d}.tar"
        if path.exists():
            continue
        with ClipShardWriter(str(path), frame_format="jpg", quality=90) as w:
            for c in range(clips_per_shard):
                w.write(Clip(f"s{s:06d}c{c:03d}", frames, ClipMetadata(fps=30.0, intrinsics=K)))
    return str(folder / "bench-*.tar")


def _spec(inputs: str, output: str, latency: float, replicas: int, H: int, W: int, clips_in_flight: int = 6,
          flow: bool = True):
    return load_spec(
        {
            "inputs": {"shards": [inputs]},
            "output": {"url": output},
            "model": {"name": "stand_in", "stand_in_latency_s": latency, "batch_windows": 4},
            "flow": {"name": "dis", "dis_preset": "ultrafast"} if flow else {"name": "none"},
            "tracks": {"enabled": flow, "grid_size": 20},
            "resolution": {"height": H, "width": W, "resize": "none"},
            "resources": {"model_replicas": replicas, "cpus_per_replica": 0, "max_clips_in_flight": clips_in_flight,
                          "max_shards_in_flight": 2},
        }
    )


def make_synthetic_rgbd_shard(folder: Path, T: int, H: int, W: int, clips: int = 2) -> str:
    path = folder / "rgbd-000000.tar"
    if not path.exists():
        with ClipShardWriter(str(path), frame_format="jpg") as w:
            for c in range(clips):
                syn = render_clip(SceneConfig(num_frames=T, height=H, width=W), seed=c)
                meta = ClipMetadata(fps=syn.fps, intrinsics=syn.intrinsics.astype(np.float64))
                w.write(Clip(f"rgbd{c:03d}", syn.frames, meta, depth=syn.depth))
    return str(path)


def _rgbd_spec(inputs: str, output: str, H: int, W: int):
    return load_spec(
        {
            "inputs": {"shards": [inputs]},
            "output": {"url": output},
            "depth": {"source": "provided"},
            "intrinsics": {"source": "supplied"},
            "flow": {"dis_preset": "fast"},
            "tracks": {"grid_size": 35},
            "resolution": {"height": H, "width": W, "resize": "none"},
            "resources": {"cpus_per_replica": 0},
        }
    )


def stage_throughput(spec, inputs: str, clips: int = 3) -> dict[str, float]:
    """Frames/s of ONE CPU for each CPU stage measured alone, in this process, one clip after another:
    decode, correspond, finish (stand-in windows), encode+commit (a local writer)."""
    import glob

    url = sorted(glob.glob(inputs))[0]
    refs = list_shard(url)[:clips]
    pred = SerializedPredictor(get_predictor(spec))
    t = {"decode": 0.0, "correspond": 0.0, "finish": 0.0, "encode_commit": 0.0}
    frames = 0
    with tempfile.TemporaryDirectory() as tmp:
        writer = ShardOutputWriter(tmp, "bench", spec_hash="bench", depth_units=spec.depth_units)
        for ref in refs:
            t0 = time.perf_counter()
            p = stages.decode_stage(spec, "bench", url, ref)
            t1 = time.perf_counter()
            p = stages.correspond_stage(spec, p)
            t2 = time.perf_counter()
            (w,) = stages.infer_clips(pred, [p], spec.model.batch_windows)
            t3 = time.perf_counter()
            result, row = stages.finish_stage(spec, "bench", p, w)
            t4 = time.perf_counter()
            writer.add_clip(result, row)
            t5 = time.perf_counter()
            t["decode"] += t1 - t0
            t["correspond"] += t2 - t1
            t["finish"] += t4 - t3
            t["encode_commit"] += t5 - t4
            frames += p.num_frames
        t0 = time.perf_counter()
        writer.commit({})
        t["encode_commit"] += time.perf_counter() - t0
    return {k: frames / v if v > 0 else float("inf") for k, v in t.items()}


# (e): run by a subprocess on a tree (this one or --baseline-tree), whatever that tree's bench module is called
_STAGE_SCRIPT = """
import json, sys, time
import cv2, torch
torch.set_num_threads(1)
cv2.setNumThreads(1)
try:
    from service.bench import pipeline as bench
except ImportError:  # trees before the bench package
    from service import bench
url, out, height, width, clips = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
spec = bench._rgbd_spec(url, out, height, width)
bench.stage_throughput(spec, url, clips=1)  # warm-up: imports, the flow provider, first-call caches
time.perf_counter = time.process_time  # the stages' own clock reads process CPU time from here on
fps = bench.stage_throughput(spec, url, clips=clips)
print("STAGES " + json.dumps({k: 1000.0 / v for k, v in fps.items()}))
import resource
print("PEAK_RSS_MB " + str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
"""


def steady_fps(times: list[float], frames_per_clip: int) -> float:
    """Frames/s over the middle half of a job's clip events (`times`, seconds, in order): clips finished between
    event i = n//4 and event j = n-1-n//4, over times[j] - times[i] (NaN with fewer than 3 clips or no time)."""
    n = len(times)
    i, j = n // 4, n - 1 - n // 4
    if n < 3 or j <= i or not times[j] > times[i]:
        return float("nan")
    return (j - i) * frames_per_clip / (times[j] - times[i])


def stage_cpu_ms(tree: str, shard: str, height: int, width: int, clips: int) -> tuple[dict[str, float], float]:
    """(CPU ms per frame of each CPU stage (decode, correspond, finish, encode_commit) on the RGB-D `shard`,
    peak RSS in MB of the measuring process), measured by `_STAGE_SCRIPT` in a fresh one-thread subprocess
    importing the code of `tree` (the peak covers its imports, the warm-up clip and the measured clips)."""
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as out:
        done = subprocess.run([sys.executable, "-c", _STAGE_SCRIPT, shard, out, str(height), str(width), str(clips)],
                              cwd=tree, env=env, capture_output=True, text=True, timeout=3600)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("STAGES ")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"stage measurement on {tree} failed (exit {done.returncode}): {done.stderr[-2000:]}")
    rss = [float(ln.split()[1]) for ln in done.stdout.splitlines() if ln.startswith("PEAK_RSS_MB ")]
    return json.loads(lines[-1][len("STAGES "):]), (rss[-1] if rss else float("nan"))


def stage_table(args: argparse.Namespace, work: Path) -> dict:
    """(e): {"HxW" (one length) or "HxW/Tfr": {"before"?: {stage: ms}, "after": {stage: ms}, "load_*": ...,
    "peak_rss_mb_*": ...}} and prints the table."""
    here = str(Path(__file__).resolve().parents[2])
    sizes = list(zip(args.stage_hw[0::2], args.stage_hw[1::2]))
    trees = ([("before", str(Path(args.baseline_tree).resolve()))] if args.baseline_tree else []) + [("after", here)]
    table: dict = {}
    lengths = list(args.stage_frames)
    for height, width in sizes:
        for frames in lengths:
            folder = f"rgbd-stages-{height}x{width}" + (f"-{frames}fr" if frames != 24 else "")
            shard = make_synthetic_rgbd_shard(work / folder, frames, height, width, clips=args.stage_clips)
            row: dict = {}
            for name, tree in trees:
                row[name], row[f"peak_rss_mb_{name}"] = stage_cpu_ms(tree, shard, height, width, args.stage_clips)
                row[f"load_{name}"] = round(os.getloadavg()[0], 2)
                row[name]["total"] = sum(row[name].values())
            table[f"{height}x{width}" if len(lengths) == 1 else f"{height}x{width}/{frames}fr"] = row
    stages = ["decode", "correspond", "finish", "encode_commit", "total"]
    print(f"(e) CPU ms per frame, RGB-D clips of {'/'.join(map(str, lengths))} frames, one thread, all stages on"
          + (f" (before = {args.baseline_tree})" if args.baseline_tree else ""))
    head = f"{'size':<15}{'stage':<15}" + "".join(f"{n:>10}" for n, _ in trees)
    print(head + ("     ratio" if len(trees) == 2 else ""))
    for size, row in table.items():
        for stage in stages:
            values = [row[n][stage] for n, _ in trees]
            ratio = f"{values[0] / values[1]:>10.2f}" if len(values) == 2 and values[1] > 0 else ""
            print(f"{size:<15}{stage:<15}" + "".join(f"{v:>10.1f}" for v in values) + ratio)
        print(f"{'':<15}{'peak RSS MB':<15}" + "".join(f"{row[f'peak_rss_mb_{n}']:>10.0f}" for n, _ in trees))
        print(f"{'':<15}{'load average':<15}" + "".join(f"{row[f'load_{n}']:>10.2f}" for n, _ in trees))
    return table


def _rss_tree(root_pid: int) -> tuple[int, int]:
    """(RSS of root_pid, summed RSS of root_pid and all its descendants) in bytes, from /proc."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as f:
                fields = dict(line.split(":", 1) for line in f if ":" in line)
        except OSError:
            continue
        pid, ppid = int(entry), int(fields.get("PPid", "0").strip())
        children.setdefault(ppid, []).append(pid)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    total, stack = 0, [root_pid]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, []))
    return rss.get(root_pid, 0), total


class PeakRSS:
    """Samples the RSS of this process and of all its descendants (the local Ray cluster)."""

    def __init__(self, interval: float = 0.25):
        self.interval = interval
        self.peak_driver = 0
        self.peak_total = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            driver, total = _rss_tree(os.getpid())
            self.peak_driver = max(self.peak_driver, driver)
            self.peak_total = max(self.peak_total, total)
            self._stop.wait(self.interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *_):
        self._stop.set()
        self._thread.join()


def run(args: argparse.Namespace) -> int:
    import ray


    work = Path(args.workdir or tempfile.mkdtemp(prefix="egomono4d-bench-"))
    H, W, T = args.height, args.width, args.frames
    figures: dict = {"load_average_start": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(f"load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (figures are only as clean "
          "as the machine is idle)")
    if args.stages_only or "e" not in args.skip:
        figures["e_stage_cpu_ms_per_frame"] = stage_table(args, work)
    if args.stages_only:
        figures["load_average_end"] = round(os.getloadavg()[0], 2)
        if args.json:
            Path(args.json).write_text(json.dumps(figures, indent=2))
        print(json.dumps(figures, indent=2))
        return 0
    shards = make_shards(work / "shards", args.shards, args.clips_per_shard, T, H, W)
    windows_per_clip = len(plan_windows(T, 4, 1))
    ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    pool = WarmPool()  # replicas outlive a job (a long-running service): start-up is paid before the window
    try:
        flow = not args.no_flow
        alone = stage_throughput(_spec(shards, str(work / "alone"), 0.0, 1, H, W, flow=flow), shards)
        figures["stage_fps_alone_per_cpu"] = {k: round(v, 2) for k, v in alone.items()}
        print("stages alone (frames/s on one CPU): " + ", ".join(f"{k} {v:.1f}" for k, v in alone.items()))

        def e2e(latency: float, replicas: int, tag: str, inputs: str = shards, hw: tuple[int, int] = (H, W)):
            out = str(work / f"out-{tag}")
            times: list[float] = []
            spec = _spec(inputs, out, latency, replicas, *hw, flow=flow)
            if not args.cold:
                pool.warm(spec)
            s = run_job(spec, warm_pool=None if args.cold else pool,
                        on_event=lambda kind, info: times.append(time.perf_counter()) if kind == "clip" else None)
            s.steady_fps = steady_fps(times, T)
            stand_in_fps = T / (windows_per_clip * latency) * replicas
            # CPU stages share the CPUs: their combined throughput is n_cpus / sum of per-frame seconds
            cpu_fps = args.num_cpus / sum(1.0 / v for v in alone.values())
            return s, stand_in_fps, cpu_fps, out

        # warm-up (worker start-up, imports) so timings measure the steady pipeline
        run_job(_spec(make_shards(work / "warm", 1, 1, T, H, W), str(work / "out-warm"), 0.001, 1, H, W))
        if "a" not in args.skip or "b" not in args.skip:
            s100, own100, cpu100, _ = e2e(0.1, 1, "100ms-1")
            figures["a_100ms"] = {
                "end_to_end_fps": round(s100.frames_per_s, 2),
                "stand_in_fps": round(own100, 2),
                "efficiency": round(s100.frames_per_s / own100, 3),
                "steady_state_efficiency": round(s100.steady_fps / own100, 3),
                "cpu_stage_fps": round(cpu100, 2),
                "replica_busy_fraction": round(s100.replica_busy_fraction, 3),
            }
            print(f"(a) 100 ms/window, 1 replica: {s100.frames_per_s:.2f} frames/s end to end, stand-in alone "
                  f"{own100:.2f} -> efficiency {s100.frames_per_s / own100:.3f} (steady state "
                  f"{s100.steady_fps / own100:.3f}) (goal >= 0.95)")
        if "a" not in args.skip:
            s20, own20, cpu20, _ = e2e(0.02, 1, "20ms-1")
            bound = min(own20, cpu20)
            figures["a_20ms"] = {
                "end_to_end_fps": round(s20.frames_per_s, 2),
                "stand_in_fps": round(own20, 2),
                "cpu_stage_fps": round(cpu20, 2),
                "slowest_stage_fps": round(bound, 2),
                "efficiency_vs_slowest": round(s20.frames_per_s / bound, 3),
                "steady_state_efficiency_vs_slowest": round(s20.steady_fps / bound, 3),
            }
            print(f"(a) 20 ms/window: {s20.frames_per_s:.2f} frames/s; stand-in {own20:.2f}, CPU stages "
                  f"{cpu20:.2f} -> efficiency vs slowest stage {s20.frames_per_s / bound:.3f} (steady state "
                  f"{s20.steady_fps / bound:.3f}) (goal >= 0.9)")
        if "b" not in args.skip:
            s2, _, _, _ = e2e(0.1, 2, "100ms-2")
            ratio = s2.frames_per_s / s100.frames_per_s
            sh, sw = args.scaling_hw
            light = make_shards(work / f"shards-{sh}x{sw}", args.shards, args.clips_per_shard, T, sh, sw)
            l1, _, _, _ = e2e(0.1, 1, "light-1", light, (sh, sw))
            l2, _, _, _ = e2e(0.1, 2, "light-2", light, (sh, sw))
            figures["b_scaling"] = {
                f"{H}x{W}": {"fps_1": round(s100.frames_per_s, 2), "fps_2": round(s2.frames_per_s, 2),
                             "speedup": round(ratio, 3)},
                f"{sh}x{sw}": {"fps_1": round(l1.frames_per_s, 2), "fps_2": round(l2.frames_per_s, 2),
                               "speedup": round(l2.frames_per_s / l1.frames_per_s, 3),
                               "steady_state_speedup": round(l2.steady_fps / l1.steady_fps, 3)},
            }
            print(f"(b) 2 replicas vs 1 at 100 ms/window: {H}x{W}: {s2.frames_per_s:.2f} vs {s100.frames_per_s:.2f} "
                  f"frames/s -> {ratio:.2f}x (CPU stages bound on {args.num_cpus} CPUs); {sh}x{sw}: "
                  f"{l2.frames_per_s:.2f} vs {l1.frames_per_s:.2f} -> {l2.frames_per_s / l1.frames_per_s:.2f}x "
                  "(goal >= 1.8x)")
        if "c" not in args.skip:
            mem = {}
            for n in args.memory_shards:
                small = make_shards(work / f"mem-{n}", n, 1, 8, 64, 96)
                with PeakRSS() as peak:
                    run_job(_spec(small, str(work / f"out-mem-{n}"), 0.001, 1, 64, 96))
                mem[n] = (peak.peak_driver, peak.peak_total)
            few, many = args.memory_shards
            figures["c_memory_mb"] = {str(n): {"driver": round(d / 2**20, 1), "driver_and_workers": round(t / 2**20, 1)}
                                      for n, (d, t) in mem.items()}
            print(f"(c) peak RSS, {few} vs {many} shards: driver {mem[few][0] / 2**20:.0f} vs "
                  f"{mem[many][0] / 2**20:.0f} MB; driver+workers {mem[few][1] / 2**20:.0f} vs "
                  f"{mem[many][1] / 2**20:.0f} MB (goal: flat)")
        if "d" not in args.skip:
            # realistic content: rendered synthetic RGB-D clips (textured room, moving bodies) through the
            # provided-depth path, so depth / confidence / masks are real, not the stand-in's constants
            rgbd = make_synthetic_rgbd_shard(work / "rgbd", T=12, H=H, W=W)
            out = str(work / "out-bytes")
            run_job(_rgbd_spec(rgbd, out, H, W))
            manifests = open_output(out).manifests.values()
            frames = sum(m["num_frames"] for m in manifests)
            per_table = {t: sum(m["bytes"][t] for m in manifests) / frames for t in ("frames", "tracks3d", "clips")}
            total = sum(per_table.values())
            figures["d_bytes_per_frame"] = {k: round(v) for k, v in per_table.items()} | {"total": round(total)}
            print(f"(d) output bytes per frame at {H}x{W} without points: {total / 1e6:.3f} MB "
                  f"(frames {per_table['frames'] / 1e6:.3f}, tracks3d {per_table['tracks3d'] / 1e6:.4f}) (goal <= 0.35)")
    finally:
        pool.shutdown()
        ray.shutdown()
    figures["load_average_end"] = round(os.getloadavg()[0], 2)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures, indent=2))
    print(f"(work dir: {work}; pid {os.getpid()})")
    return 0
