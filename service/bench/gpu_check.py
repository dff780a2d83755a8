"""`make gpu-check` / `egomono4d bench gpu-check`: one prepared check of a machine with one CUDA GPU.

Runs, in this order and within `--budget-s` (default 480 s = 8 minutes; a section that would start after
the budget is recorded as "not run: budget"), each section isolated (its error is recorded, the next one
runs):
  1. cuda_tests: the CUDA tests of the suite (every test file that asks `torch.cuda.is_available()`),
     pytest in a subprocess: passed / failed / skipped counts;
  2. parity: the EgoMono4D network (ViT-S/14) with the deterministic parity weights of
     `--parity-dir` (/work/shared/parity: no network weights needed) on the GPU in float32 against
     the CPU reference window (window_parity.npz): max error / max |value| per output; and under
     bfloat16 autocast, its deviation from the GPU float32 outputs;
  3. model: `bench model` figures for vits14 and vitl14 (random weights) in bfloat16 at 1, 2 and 4
     windows per forward (4 frames at 288×384): frames/s and peak GPU memory;
  4. gmflow: GMFlow (deterministic weights of gmflow_state_dict_manifest.json) on the GPU against the
     CPU reference pair (gmflow_parity.npz) in float32, and its frames/s on a 288×384 clip;
  5. job: a 1-replica reconstruct job on the GPU (vits14, random weights, bfloat16) with GMFlow
     correspondence on the GPU over `--job-shards` rendered RGB-D shards: frames/s end to end, host
     CPU ms per frame (process and Ray workers' CPU time over frames), GPU busy share from
     `torch.cuda` (kernel time is not exposed: the share of the replica's forward time in the job's
     wall time, from the job summary) and peak GPU memory of this process;
  6. train: 20 optimizer steps of vits14 in bfloat16 autocast on synthetic batches (2 clips of 4 frames
     at 288×384): steps/s, peak GPU memory.
Prints one table and writes it as JSON (`--json`, default gpu-check.json). Without CUDA it prints one
line saying so, writes {"skipped": true, "reason": ...} and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_PARITY = Path(os.environ.get("EGOMONO4D_PARITY_DIR", "/work/shared/parity"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=Path("gpu-check.json"), help="where the table goes as JSON")
    parser.add_argument("--parity-dir", type=Path, default=DEFAULT_PARITY, help="the parity fixtures folder")
    parser.add_argument("--budget-s", type=float, default=480.0, help="no section starts after this many seconds")
    parser.add_argument("--job-shards", type=int, default=3, help="synthetic shards of the GPU job")
    parser.add_argument("--sections", nargs="*", default=None,
                        choices=["cuda_tests", "parity", "model", "gmflow", "job", "train"], help="run only these")


def cuda_reason() -> str | None:
    """None when one CUDA device is usable, else why the check is skipped."""
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - torch is a dependency
        return f"torch not importable ({exc})"
    if not torch.cuda.is_available():
        return "no CUDA device (torch.cuda.is_available() is False)"
    return None


def _weights(parity_dir: Path, manifest: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location("deterministic_weights", parity_dir / "deterministic_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.state_dict_from_manifest(str(parity_dir / manifest))


def _rel(got, want) -> float:
    import torch

    got, want = torch.as_tensor(got).float().cpu(), torch.as_tensor(want).float().cpu()
    return float((got - want).abs().max() / want.abs().max().clamp_min(1e-12))


def section_cuda_tests(args) -> dict:
    files = sorted(str(p.relative_to(REPO)) for p in (REPO / "tests").rglob("test_*.py")
                   if "cuda.is_available" in p.read_text(errors="ignore"))
    if not files:
        return {"files": 0}
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *files], cwd=REPO,
                          capture_output=True, text=True, timeout=240)
    tail = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr[-300:]
    return {"files": len(files), "exit": done.returncode, "summary": tail}


def section_parity(args) -> dict:
    import numpy as np
    import torch

    from egomono4d.model import build_model, load_official_state_dict  # lazy: a missing torch is reported

    window = dict(np.load(args.parity_dir / "window_parity.npz"))
    model = build_model("vits14", device="meta")
    load_official_state_dict(model, _weights(args.parity_dir, "state_dict_manifest.json"))
    model = model.to("cuda").eval()
    inputs = [torch.from_numpy(window[k]).cuda() for k in ("videos", "flows_forward", "flows_backward")]
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    with torch.inference_mode():
        fp32 = model.forward_window(*inputs)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            bf16 = model.forward_window(*inputs)
    names = [("depths", "depths"), ("surfaces", "surfaces"), ("intrinsics", "intrinsics"),
             ("extrinsics", "extrinsics"), ("weights", "backward_correspondence_weights")]
    out = {f"fp32_vs_cpu_reference.{ours}": _rel(getattr(fp32, ours), window[theirs]) for ours, theirs in names}
    out |= {f"bf16_vs_gpu_fp32.{ours}": _rel(getattr(bf16, ours), getattr(fp32, ours)) for ours, _ in names}
    out["fp32_within_1e-4"] = all(v <= 1e-4 for k, v in out.items() if k.startswith("fp32"))
    return out


def _time_forward(model, inputs, dtype, repeats: int = 3) -> float:
    import torch

    with torch.inference_mode(), torch.autocast("cuda", dtype=dtype):
        model.forward_window(*inputs)
        torch.cuda.synchronize()
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.forward_window(*inputs)
            torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
    return best


def section_model(args) -> dict:
    import torch

    from egomono4d.model import build_model  # lazy: a missing torch is reported

    out = {}
    for preset in ("vits14", "vitl14"):
        torch.manual_seed(0)
        model = build_model(preset).to("cuda").eval()
        for batch in (1, 2, 4):
            g = torch.Generator().manual_seed(0)
            flows = 0.01 * torch.randn(batch, 3, 288, 384, 2, generator=g)
            inputs = [torch.rand(batch, 4, 3, 288, 384, generator=g).cuda(), flows.cuda(), (-flows).cuda()]
            torch.cuda.reset_peak_memory_stats()
            seconds = _time_forward(model, inputs, torch.bfloat16)
            out[f"{preset}.bf16.b{batch}.frames_per_s"] = round(batch * 4 / seconds, 2)
            out[f"{preset}.bf16.b{batch}.peak_gb"] = round(torch.cuda.max_memory_allocated() / 1e9, 2)
        del model
        torch.cuda.empty_cache()
    return out


def _gmflow_file(parity_dir: Path, folder: Path) -> Path:
    import torch

    path = folder / "gmflow-deterministic.pth"
    if not path.exists():
        torch.save(_weights(parity_dir, "gmflow_state_dict_manifest.json"), path)
    return path


def section_gmflow(args) -> dict:
    import numpy as np
    import torch

    from egomono4d.correspondence.flow import FlowConfig, GMFlowProvider  # lazy: a missing torch is reported

    folder = Path(tempfile.mkdtemp(prefix="gpu-check-"))
    weights = _gmflow_file(args.parity_dir, folder)
    ref = dict(np.load(args.parity_dir / "gmflow_parity.npz"))
    from egomono4d.model.gmflow import GMFlow  # lazy: a missing torch is reported

    model = GMFlow.from_state_dict(weights).to("cuda").eval()
    with torch.inference_mode():
        flow = model(torch.from_numpy(ref["image0"])[None].cuda(), torch.from_numpy(ref["image1"])[None].cuda())[0]
    out = {"fp32_vs_cpu_reference": _rel(flow, ref["flow"])}
    provider = GMFlowProvider(FlowConfig(name="gmflow", weights=str(weights), device="cuda"))
    frames = (np.random.default_rng(0).random((8, 288, 384, 3)) * 255).astype(np.uint8)
    provider.compute(frames[:2])  # warm-up
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    provider.compute(frames)
    torch.cuda.synchronize()
    out["clip_frames_per_s_288x384"] = round(len(frames) / (time.perf_counter() - t0), 2)
    return out


def section_job(args) -> dict:
    import resource

    import ray
    import torch

    from jobs.spec import load_spec  # lazy: a missing torch is reported
    from service.bench.pipeline import make_synthetic_rgbd_shard  # lazy: a missing torch is reported
    from service.runtime import run_job  # lazy: a missing torch is reported

    folder = Path(tempfile.mkdtemp(prefix="gpu-check-job-"))
    weights = _gmflow_file(args.parity_dir, folder)
    shards = []
    for s in range(args.job_shards):
        sub = folder / f"s{s}"
        sub.mkdir()
        shards.append(make_synthetic_rgbd_shard(sub, 24, 288, 384, clips=2))
    spec = load_spec({
        "inputs": {"shards": shards},
        "output": {"url": str(folder / "out")},
        "model": {"name": "egomono4d", "preset": "vits14", "allow_random_weights": True, "device": "cuda",
                  "dtype": "bfloat16"},
        "flow": {"name": "gmflow", "weights": str(weights), "device": "cuda"},
        "resolution": {"height": 288, "width": 384, "resize": "none"},
        "resources": {"model_replicas": 1, "gpus_per_replica": 1, "gpus_per_correspond": 1},
    })
    ray.init(address="local", include_dashboard=False, log_to_driver=False)
    try:
        torch.cuda.reset_peak_memory_stats()
        c0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        summary = run_job(spec)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    finally:
        ray.shutdown()
    cpu = sum(b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime for a, b in zip(c0, c1))
    frames = max(1, int(getattr(summary, "frames", 0) or round(summary.frames_per_s * wall)))
    return {"frames": frames, "frames_per_s": round(summary.frames_per_s, 2),
            "host_cpu_ms_per_frame": round(1000 * cpu / frames, 1),
            "replica_busy_fraction": round(float(getattr(summary, "replica_busy_fraction", float("nan"))), 3),
            "note": "host CPU = this process + reaped children (Ray workers that exited); GPU share = replica busy"}


def section_train(args) -> dict:
    import torch

    from egomono4d.losses import batch_from_fields, losses_on_batch  # lazy: a missing torch is reported
    from egomono4d.model import build_model  # lazy: a missing torch is reported

    torch.manual_seed(0)
    model = build_model("vits14").to("cuda").train()
    for p in model.backbone.unidepth.pixel_encoder.parameters():
        p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5)
    b, f, h, w, n = 2, 4, 288, 384, 64
    g = torch.Generator().manual_seed(0)
    flow = 0.01 * torch.randn(b, f - 1, h, w, 2, generator=g)
    depth = 2 + 0.1 * torch.rand(b, f, h, w, 1, generator=g)
    xy = torch.stack(torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")[::-1], -1)
    batch = batch_from_fields({
        "videos": torch.rand(b, f, 3, h, w, generator=g), "flows_forward": flow, "flows_backward": -flow,
        "flows_forward_mask": torch.ones(b, f - 1, h, w), "flows_backward_mask": torch.ones(b, f - 1, h, w),
        "prior_points": torch.cat([(xy - 0.5) * depth, depth], -1), "non_flying": torch.ones(b, f, h, w),
        "static_masks": torch.ones(b, f, h, w), "track_xy": torch.rand(b, f, n, 2, generator=g),
        "track_visibility": torch.ones(b, f, n, dtype=torch.bool),
    })
    torch.cuda.reset_peak_memory_stats()

    def step():
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            losses = losses_on_batch(model, batch)
        losses["loss_total"].backward()
        optimizer.step()
        return float(losses["loss_total"].detach())

    step()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(20):
        loss = step()
    torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    return {"steps": 20, "steps_per_s": round(20 / seconds, 3), "peak_gb": round(torch.cuda.max_memory_allocated() / 1e9, 2),
            "last_loss_finite": bool(loss == loss and abs(loss) != float("inf"))}


SECTIONS = [("cuda_tests", section_cuda_tests), ("parity", section_parity), ("model", section_model),
            ("gmflow", section_gmflow), ("job", section_job), ("train", section_train)]


def run(args: argparse.Namespace) -> int:
    reason = cuda_reason()
    if reason is not None:
        print(f"gpu-check: skipped: {reason}")
        args.json.write_text(json.dumps({"skipped": True, "reason": reason}, indent=1))
        return 0
    import torch

    start = time.perf_counter()
    table: dict = {"device": torch.cuda.get_device_name(0), "load_average": round(os.getloadavg()[0], 2)}
    for name, fn in SECTIONS:
        if args.sections is not None and name not in args.sections:
            continue
        if time.perf_counter() - start > args.budget_s:
            table[name] = {"status": f"not run: budget of {args.budget_s:.0f} s spent"}
            continue
        t0 = time.perf_counter()
        try:
            table[name] = {"status": "ok", **fn(args)}
        except Exception as exc:  # one section's failure is recorded; the next runs
            table[name] = {"status": f"error: {type(exc).__name__}: {str(exc)[:300]}"}
        table[name]["seconds"] = round(time.perf_counter() - t0, 1)
        args.json.write_text(json.dumps(table, indent=1))  # partial results survive a later hang
    table["total_seconds"] = round(time.perf_counter() - start, 1)
    print(f"gpu-check on {table['device']} ({table['total_seconds']} s, load average {table['load_average']})")
    print(f"{'section':<12}{'figure':<44}{'value':>14}")
    for name, _ in SECTIONS:
        for key, value in (table.get(name) or {}).items():
            print(f"{name:<12}{key:<44}{value!s:>14}")
    args.json.write_text(json.dumps(table, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gpu-check", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
