"""`make gpu-check` without a usable CUDA device: one line saying why, {"skipped": true, ...} as JSON, exit 0
(the same command a GPU machine runs, with CUDA hidden)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def test_gpu_check_skips_cleanly_without_cuda(tmp_path):
    out = tmp_path / "gpu-check.json"
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    done = subprocess.run([sys.executable, "-m", "service.bench.gpu_check", "--json", str(out)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines() == ["gpu-check: skipped: no CUDA device (torch.cuda.is_available() is False)"]
    assert json.loads(out.read_text()) == {"skipped": True,
                                           "reason": "no CUDA device (torch.cuda.is_available() is False)"}


def test_makefile_target_runs_the_check():
    text = (REPO / "Makefile").read_text()
    assert "\ngpu-check: setup\n\t$(PY) -m service.bench.gpu_check" in text
