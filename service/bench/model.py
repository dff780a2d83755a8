"""`egomono4d bench model`: speed and memory of `EgoMono4D.forward_window` (a benchmark, not a test).

Times one window (default: `vits14`, B=1, 4 frames, 288×384, CPU, float32) and prints
frames/s, seconds per window, the ratio to the reference's ~23 s per window on the 2-core
CI machines (ratio > 1 = faster), and peak memory (process peak RSS on CPU, peak allocated
on CUDA). `--autocast bfloat16|float16` runs the same window under autocast and prints the
largest error of every output against float32 (relative to the output's max |value|).
CPU-seconds are printed too: on a shared machine wall time depends on the load, and
CPU-s / threads estimates the wall time of an unloaded one.
Weights: random (seeded) by default; `--parity-dir ../shared/parity` loads the deterministic
parity weights of the preset's manifest (vits14/vitl14) and uses the parity window's frames.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import sys
import time
from pathlib import Path

import torch

from egomono4d.model.loading import load_official_state_dict
from egomono4d.model.network import build_model

REFERENCE_SECONDS_PER_WINDOW = 23.0
MANIFESTS = {"vits14": "state_dict_manifest.json", "vitl14": "state_dict_manifest_vitl14.json"}
OUTPUT_NAMES = ("depths", "surfaces", "intrinsics", "extrinsics", "weights")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset", default="vits14", help="model preset: tiny, vits14, vitl14 (default vits14)"
    )
    parser.add_argument("--frames", type=int, default=4, help="frames per window (default 4)")
    parser.add_argument("--height", type=int, default=288)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument(
        "--batch", type=int, nargs="+", default=[1], help="windows per forward; several values sweep"
    )
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per setting (best is reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs before timing")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    parser.add_argument(
        "--autocast", choices=["none", "bfloat16", "float16"], default="none", help="also time under autocast"
    )
    parser.add_argument("--parity-dir", type=Path, default=None, help="use the parity weights and window")
    parser.add_argument("--reference-seconds", type=float, default=REFERENCE_SECONDS_PER_WINDOW)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")


def _peak_memory_gb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 1e9
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB on Linux


def _parity_weights(parity_dir: Path, preset: str) -> dict[str, torch.Tensor]:
    spec = importlib.util.spec_from_file_location(
        "deterministic_weights", parity_dir / "deterministic_weights.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.state_dict_from_manifest(str(parity_dir / MANIFESTS[preset]))


def _inputs(args: argparse.Namespace, batch: int, device: torch.device):
    if args.parity_dir is not None and (args.frames, args.height, args.width) == (4, 288, 384):
        import numpy as np

        ref = np.load(args.parity_dir / "window_parity.npz")
        tensors = [torch.from_numpy(ref[k]) for k in ("videos", "flows_forward", "flows_backward")]
    else:
        g = torch.Generator().manual_seed(0)
        f, h, w = args.frames, args.height, args.width
        flows = 0.01 * torch.randn(1, f - 1, h, w, 2, generator=g)
        tensors = [torch.rand(1, f, 3, h, w, generator=g), flows, -flows]
    return [t.expand(batch, *t.shape[1:]).contiguous().to(device) for t in tensors]


def _time(model, inputs, device, repeats: int, warmup: int, dtype: torch.dtype | None):
    def once():
        ctx = (
            torch.autocast(device.type, dtype=dtype)
            if dtype is not None
            else torch.autocast(device.type, enabled=False)
        )
        with torch.inference_mode(), ctx:
            out = model.forward_window(*inputs)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return out

    for _ in range(warmup):
        once()
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(max(1, repeats)):
        start, start_cpu = time.perf_counter(), time.process_time()
        out = once()
        elapsed = time.perf_counter() - start
        if elapsed < best:
            best, best_cpu = elapsed, time.process_time() - start_cpu
    return best, best_cpu, out


def run(args: argparse.Namespace) -> int:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    weights = "random (seed 0)"
    if args.parity_dir is not None:
        if args.preset not in MANIFESTS:
            print(f"bench model: no parity manifest for preset {args.preset!r}", file=sys.stderr)
            return 2
        model = build_model(args.preset, device="meta")
        load_official_state_dict(model, _parity_weights(args.parity_dir, args.preset))
        weights = "deterministic parity weights"
    else:
        model = build_model(args.preset)
    model = model.to(device).eval()
    print(
        f"bench model: preset={args.preset} weights={weights} device={device} threads={torch.get_num_threads()} "
        f"frames={args.frames} size={args.height}x{args.width}"
    )
    results = []
    for batch in args.batch:
        inputs = _inputs(args, batch, device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        seconds, cpu_seconds, reference = _time(model, inputs, device, args.repeats, args.warmup, None)
        row = {
            "batch": batch,
            "dtype": "float32",
            "seconds_per_forward": seconds,
            "cpu_seconds_per_forward": cpu_seconds,
            "frames_per_second": batch * args.frames / seconds,
            "ratio_to_reference": args.reference_seconds * batch / seconds,
            "peak_memory_gb": _peak_memory_gb(device),
        }
        results.append(row)
        print(
            f"  B={batch} float32: {seconds:.2f} s/forward ({cpu_seconds:.1f} CPU-s), "
            f"{row['frames_per_second']:.2f} frames/s, "
            f"ratio to reference ({args.reference_seconds:g} s/window) {row['ratio_to_reference']:.2f}, "
            f"peak memory {row['peak_memory_gb']:.2f} GB"
        )
        if args.autocast != "none":
            dtype = getattr(torch, args.autocast)
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            seconds_ac, _, out = _time(model, inputs, device, args.repeats, args.warmup, dtype)
            errors, mean_errors = {}, {}
            for name in OUTPUT_NAMES:
                ref, got = getattr(reference, name).float(), getattr(out, name).float()
                scale = ref.abs().max().clamp_min(1e-12)
                errors[name] = float((got - ref).abs().max() / scale)
                mean_errors[name] = float((got - ref).abs().mean() / scale)
            row_ac = {
                "batch": batch,
                "dtype": args.autocast,
                "seconds_per_forward": seconds_ac,
                "frames_per_second": batch * args.frames / seconds_ac,
                "ratio_to_reference": args.reference_seconds * batch / seconds_ac,
                "peak_memory_gb": _peak_memory_gb(device),
                "relative_error_vs_float32": errors,
                "mean_relative_error_vs_float32": mean_errors,
            }
            results.append(row_ac)
            err_text = ", ".join(f"{k} {v:.1e} (mean {mean_errors[k]:.1e})" for k, v in errors.items())
            print(
                f"  B={batch} autocast {args.autocast}: {seconds_ac:.2f} s/forward, "
                f"{row_ac['frames_per_second']:.2f} frames/s, peak memory {row_ac['peak_memory_gb']:.2f} GB; "
                f"max error / max|value| vs float32: {err_text}"
            )
    if args.json is not None:
        args.json.write_text(
            json.dumps({"preset": args.preset, "device": str(device), "results": results}, indent=1)
        )
    return 0
