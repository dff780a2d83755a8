"""WindowOutput: batching helpers keep the intrinsics source."""

from __future__ import annotations

import pytest
import torch

from egomono4d.model import WindowOutput


def _output(b: int, source: str = "predicted") -> WindowOutput:
    return WindowOutput(
        torch.rand(b, 3, 4, 5),
        torch.rand(b, 3, 4, 5, 3),
        torch.eye(3).expand(b, 3, 3, 3),
        torch.eye(4).expand(b, 3, 4, 4),
        torch.rand(b, 2, 4, 5),
        intrinsics_source=source,
    )


def test_select_concatenate_and_to_keep_tensors_and_source():
    out = _output(3, "supplied")
    parts = [out.select(0), out.select(slice(1, 3))]
    back = WindowOutput.concatenate(parts)
    assert back.intrinsics_source == "supplied"
    torch.testing.assert_close(back.depths, out.depths)
    assert back.to(dtype=torch.float64).weights.dtype == torch.float64


def test_concatenate_refuses_mixed_sources_and_empty_lists():
    with pytest.raises(ValueError, match="different intrinsics sources"):
        WindowOutput.concatenate([_output(1, "predicted"), _output(1, "supplied")])
    with pytest.raises(ValueError, match="at least one"):
        WindowOutput.concatenate([])
