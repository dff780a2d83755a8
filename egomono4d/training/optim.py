"""Which parameters train, the optimizer, and where training starts.

The reference (`pretrain.yaml`) freezes only the DINOv2 pixel encoder (`backbone.unidepth.pixel_encoder.*`).
The camera-token transformers (`backbone.camera_token_projector_list.*`) are in the weights but never
used by the forward pass (the camera tokens run through the token transformers); they are frozen too,
so DDP can run without `find_unused_parameters` (every trainable parameter gets a gradient each step).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from egomono4d.model.network import EgoMono4D

FROZEN_PREFIXES = ("backbone.unidepth.pixel_encoder.", "backbone.camera_token_projector_list.")


def freeze_for_training(model: nn.Module, prefixes: tuple[str, ...] = FROZEN_PREFIXES) -> list[str]:
    """Set `requires_grad` False on parameters under `prefixes`, True elsewhere; returns the trainable names."""
    trainable = []
    for name, param in model.named_parameters():
        frozen = name.startswith(prefixes)
        param.requires_grad_(not frozen)
        if not frozen:
            trainable.append(name)
    return trainable


def trainable_parameters(model: nn.Module) -> list[nn.Parameter]:
    return [p for p in model.parameters() if p.requires_grad]


def make_optimizer(model: nn.Module, lr: float) -> torch.optim.Adam:
    """Adam (betas 0.9/0.999, eps 1e-8, no weight decay, no schedule) over the trainable parameters."""
    params = trainable_parameters(model)
    if not params:
        raise ValueError("the model has no trainable parameters (everything frozen)")
    return torch.optim.Adam(params, lr=lr)


def clip_gradients(params: list[nn.Parameter], max_norm: float) -> float:
    """Clip the total L2 norm of the gradients to `max_norm` (in place); returns the norm before clipping
    (non-finite when some gradient is; the gradients are then left as they are)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return 0.0
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float()) for g in grads]))
    value = float(norm)
    if value == value and value not in (float("inf"), float("-inf")):
        factor = max_norm / (value + 1e-6)
        if factor < 1.0:
            for g in grads:
                g.mul_(factor)
    return value


def init_model(
    preset: str, init: str, weights: str | None = None, unidepth_config: str | None = None
) -> EgoMono4D:
    """The network training starts from (train mode, float32, CPU).

    init: `random`; `released` (the Lightning `.ckpt` / an official state dict); `unidepth` (a UniDepth V2
    `.bin` + `.json` into the backbone, adapters and heads random — as the paper); `checkpoint` (our own
    `.safetensors` + `.json`, strict, preset must match). Every load is strict (`CheckpointError`)."""
    from egomono4d.model.checkpoint_io import CheckpointError
    from egomono4d.model.loading import load_checkpoint, load_official_state_dict, load_released_checkpoint
    from egomono4d.model.network import build_model

    if init == "random":
        model = build_model(preset)
    elif init == "released":
        model, _flow, _report = load_released_checkpoint(weights, preset)
    elif init == "unidepth":
        from egomono4d.model.unidepth import UniDepthConfig

        model = build_model(preset)
        if unidepth_config is not None:
            cfg = UniDepthConfig.from_unidepth_json(unidepth_config, model.cfg.unidepth.pixels_bounds)
            if (cfg.encoder, cfg.decoder) != (model.cfg.unidepth.encoder, model.cfg.unidepth.decoder):
                raise CheckpointError(
                    f"UniDepth config {unidepth_config} does not describe the {preset!r} preset's backbone"
                )
        load_official_state_dict(model.backbone.unidepth, weights)
    elif init == "checkpoint":
        model = load_checkpoint(weights)
        if model.cfg.preset != preset:
            raise CheckpointError(f"checkpoint {weights} is a {model.cfg.preset!r} network, the spec says {preset!r}")
    else:
        raise ValueError(f"unknown init {init!r}; expected random, released, unidepth or checkpoint")
    return model.float().train()
