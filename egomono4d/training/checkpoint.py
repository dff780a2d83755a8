"""The training checkpoint folder: what `ray.train.report` uploads and `ray.train.get_checkpoint()` restores.

    <dir>/model.safetensors   the network's weights (official names: `model.checkpoint` of a reconstruct
                              spec takes this file, with `model.preset` = the config's preset)
    <dir>/model.json          {"format": "egomono4d", "config": ...} (`egomono4d.model.load_checkpoint`)
    <dir>/optimizer.pt        the optimizer's state dict (tensors, numbers: `torch.load(weights_only=True)`)
    <dir>/rng.pt              {"torch": torch RNG state (uint8 tensor)}
    <dir>/state.json          {"step": n (optimisation steps done), "nonfinite_steps": ..., "best_val_loss": ...,
                               "val_loss": ..., "skipped_clips": ...}
Nothing is unpickled beyond tensors and plain containers.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from egomono4d.model.checkpoint_io import CheckpointError

MODEL_BASENAME = "model"
FILES = ("model.safetensors", "model.json", "optimizer.pt", "rng.pt", "state.json")


def save_train_checkpoint(directory: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer,
                          state: dict) -> Path:
    """Write a checkpoint folder (see the module docstring); `model` is the bare `EgoMono4D` (not DDP)."""
    from egomono4d.model.loading import save_checkpoint

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_checkpoint(model, directory / MODEL_BASENAME)
    torch.save(optimizer.state_dict(), directory / "optimizer.pt")
    torch.save({"torch": torch.get_rng_state()}, directory / "rng.pt")
    (directory / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True))
    return directory


def read_train_state(directory: str | Path) -> dict:
    path = Path(directory) / "state.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"training checkpoint state {path} is missing or malformed: {err}") from err


def load_train_checkpoint(directory: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer | None) -> dict:
    """Restore weights (strict), optimizer state and the torch RNG from a folder; returns its state.json."""
    from egomono4d.model.loading import load_official_state_dict

    directory = Path(directory)
    missing = [f for f in FILES if not (directory / f).is_file()]
    if missing:
        raise CheckpointError(f"training checkpoint {directory} lacks {missing}")
    load_official_state_dict(model, directory / "model.safetensors")
    if optimizer is not None:
        try:
            optimizer.load_state_dict(torch.load(directory / "optimizer.pt", map_location="cpu", weights_only=True))
        except (RuntimeError, ValueError, KeyError) as err:
            raise CheckpointError(f"optimizer state of {directory} does not fit this model: {err}") from err
    rng = torch.load(directory / "rng.pt", map_location="cpu", weights_only=True)
    torch.set_rng_state(rng["torch"])
    return read_train_state(directory)
