"""Fitting tests run torch on one thread (set for the package, restored after it).

A fit's tensors are small ((pairs, 4096) sampled points, 16×96×128 clips), so a second OpenMP thread buys
little, and beside any other process (an idle Ray cluster, a neighbour's job) every op waits for it: the
recovery fit's 60 first steps took 8-11 CPU-s at one thread against 41-72 at two (load 5-7), and the whole
module 100 s against several minutes. The fit's results do not depend on it beyond float rounding (the
recovery test's MEASURED line gives both).
"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="package", autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
