"""The correspond stage's GMFlow: `flow.weights` when given, else the released checkpoint's own
GMFlow (`flow_predictor.model.*`) — and a spec with neither is refused."""

from __future__ import annotations

import pytest
import torch

from egomono4d.model import GMFlow, build_model
from jobs.spec import SpecError, load_spec


def _same(state, expected) -> bool:
    return all(torch.equal(state[k], v) for k, v in expected.items())


def _spec(tmp_path, **flow):
    return {
        "inputs": {"shards": [str(tmp_path / "x.tar")]},
        "output": {"url": str(tmp_path / "out")},
        "model": {"preset": "tiny", "checkpoint": str(tmp_path / "ptr_all_350k.ckpt")},
        "flow": {"name": "gmflow", **flow},
    }


def test_stage_uses_the_checkpoints_gmflow_unless_weights_are_given(tmp_path):
    from service.reconstruct import stages

    torch.manual_seed(7)
    inside = GMFlow().state_dict()
    ckpt = {"state_dict": {**{f"model.{k}": v for k, v in build_model("tiny").state_dict().items()},
                           **{f"flow_predictor.model.{k}": v for k, v in inside.items()}}}  # fmt: skip
    torch.save(ckpt, tmp_path / "ptr_all_350k.ckpt")
    provider = stages._flow_provider(load_spec(_spec(tmp_path)))
    assert _same(provider.model.state_dict(), inside)

    torch.manual_seed(8)
    explicit = GMFlow().state_dict()
    torch.save({"model": explicit}, tmp_path / "gmflow.pth")
    provider = stages._flow_provider(load_spec(_spec(tmp_path, weights=str(tmp_path / "gmflow.pth"))))
    assert _same(provider.model.state_dict(), explicit)


def test_gmflow_without_weights_or_checkpoint_is_a_spec_error(tmp_path):
    spec = _spec(tmp_path)
    spec["model"] = {"preset": "tiny", "allow_random_weights": True}
    with pytest.raises((SpecError, ValueError), match=r"GMFlow needs a weights file, or model\.checkpoint"):
        load_spec(spec)
