"""Loading weights into `EgoMono4D` / `UniDepth` without ever unpickling code.

Accepted sources (`load_official_state_dict(model, source)`):
- an official-format state dict (the reference's names, e.g. `backbone.unidepth.pixel_encoder...`);
- the released Lightning checkpoint (`.ckpt`: `{"state_dict": {...}}`): the network is under
  `model.`, GMFlow under `flow_predictor.model.`; everything else (optimizer state, loss
  buffers, ...) is ignored and reported in the returned `LoadReport`;
- for a `UniDepth` model: a UniDepth `.bin` (names `pixel_encoder.*`, `pixel_decoder.*`) or an
  EgoMono4D state dict (its `backbone.unidepth.` part is used);
- a path or fsspec URL (`s3://...`) to any of these as `.ckpt`/`.pth`/`.pt`/`.bin`
  (`torch.load(weights_only=True)`) or `.safetensors`.
Loading is strict: a `CheckpointError` lists missing, unexpected and mis-shaped keys. A
malformed or truncated file raises `CheckpointError` naming the file. A model built with
`build_model(..., device="meta")` is filled by assignment (no random init, no second copy of
the weights in memory).

Our own checkpoints: `save_checkpoint(model, path)` writes `<path>.safetensors` + `<path>.json`
(the config); `load_checkpoint(path)` rebuilds the model. `load_unidepth(bin, json)` builds the
prior from a UniDepth `.bin` + `.json` pair. Every path may be an fsspec URL.

GMFlow: `load_gmflow(weights, checkpoint)` takes an explicit GMFlow file when given, else the
GMFlow inside a released checkpoint (`flow_predictor.model.*`), and says which it took.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor, nn

from .checkpoint_io import (
    CheckpointError,
    is_url,
    read_bytes,
    read_state_dict,
    source_exists,
    state_dict_mismatches,
)
from .config import EgoMono4DConfig, config_from_dict, config_to_dict
from .network import EgoMono4D
from .unidepth import UniDepth, UniDepthConfig

NETWORK_PREFIX = "model."
GMFLOW_PREFIX = "flow_predictor.model."
UNIDEPTH_PREFIX = "backbone.unidepth."
log = logging.getLogger(__name__)


@dataclass
class LoadReport:
    """What a load did: number of tensors loaded, keys ignored, and GMFlow weights found alongside."""

    source: str
    loaded: int
    ignored: list[str] = field(default_factory=list)
    gmflow_state_dict: dict[str, Tensor] | None = None


def _split_sources(raw: Mapping, source: str) -> tuple[dict, list[str], dict | None]:
    """(network state dict, ignored keys, GMFlow state dict or None) of a raw checkpoint mapping."""
    if "state_dict" in raw and isinstance(raw["state_dict"], Mapping):
        ignored = [f"<top-level {k}>" for k in raw if k != "state_dict"]
        raw = raw["state_dict"]
    else:
        ignored = []
    if "model" in raw and isinstance(raw["model"], Mapping):
        raw = raw["model"]
    tensors = {k: v for k, v in raw.items() if isinstance(v, Tensor)}
    ignored += sorted(k for k in raw if k not in tensors)
    if any(k.startswith(NETWORK_PREFIX) for k in tensors):
        network = {k[len(NETWORK_PREFIX) :]: v for k, v in tensors.items() if k.startswith(NETWORK_PREFIX)}
        gmflow = {k[len(GMFLOW_PREFIX) :]: v for k, v in tensors.items() if k.startswith(GMFLOW_PREFIX)}
        ignored += sorted(k for k in tensors if not k.startswith((NETWORK_PREFIX, GMFLOW_PREFIX)))
        return network, ignored, gmflow or None
    return tensors, ignored, None


def _check_and_load(model: nn.Module, state: dict[str, Tensor], source: str) -> int:
    expected = model.state_dict()
    missing, unexpected, misshaped_keys = state_dict_mismatches(expected, state)
    misshaped = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}" for k in misshaped_keys
    ]
    if missing or unexpected or misshaped:

        def listing(title: str, items: list[str]) -> str:
            if not items:
                return ""
            head = "\n    ".join(items[:20])
            more = f"\n    ... and {len(items) - 20} more" if len(items) > 20 else ""
            return f"\n  {title} ({len(items)}):\n    {head}{more}"

        raise CheckpointError(
            f"state dict from {source} does not match {type(model).__name__}:"
            + listing("missing", missing)
            + listing("unexpected", unexpected)
            + listing("mis-shaped", misshaped)
        )
    # a model built on the meta device (no memory, no random init) takes the checkpoint's tensors as they are
    on_meta = any(t.is_meta for t in model.state_dict().values())
    model.load_state_dict(state, strict=True, assign=on_meta)
    return len(state)


def load_official_state_dict(model: nn.Module, state_dict_or_path: Mapping | str | Path) -> LoadReport:
    """Load official weights into an `EgoMono4D` or `UniDepth` (strict; see the module docstring)."""
    if isinstance(state_dict_or_path, str | Path):
        source = str(state_dict_or_path)  # a local path or an fsspec URL
        raw = read_state_dict(state_dict_or_path)
    elif isinstance(state_dict_or_path, Mapping):
        source = "<state dict>"
        raw = state_dict_or_path
    else:
        raise TypeError(f"expected a state dict or a path, got {type(state_dict_or_path).__name__}")
    network, ignored, gmflow = _split_sources(raw, source)
    if isinstance(model, UniDepth) and any(k.startswith(UNIDEPTH_PREFIX) for k in network):
        ignored += sorted(k for k in network if not k.startswith(UNIDEPTH_PREFIX))
        network = {k[len(UNIDEPTH_PREFIX) :]: v for k, v in network.items() if k.startswith(UNIDEPTH_PREFIX)}
    if not network:
        raise CheckpointError(f"{source} contains no network tensors")
    loaded = _check_and_load(model, network, source)
    return LoadReport(source=source, loaded=loaded, ignored=ignored, gmflow_state_dict=gmflow)


def _strip_suffix(source: str | Path, suffixes: tuple[str, ...]) -> str:
    text = str(source)
    for suffix in suffixes:
        if text.endswith(suffix):
            return text[: -len(suffix)]
    return text


def _read_json(source: str | Path, what: str) -> dict:
    if not source_exists(source):
        raise CheckpointError(f"{what} {source} does not exist")
    try:
        return json.loads(read_bytes(source))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{what} {source} is malformed: {err}") from err


def load_unidepth(bin_path: str | Path, json_path: str | Path | None = None) -> UniDepth:
    """The UniDepth prior from a UniDepth `.bin` (or `.safetensors`) and its `.json` (default: beside
    it); both may be fsspec URLs."""
    if json_path is None:
        json_path = _strip_suffix(bin_path, (".bin", ".safetensors", ".pth", ".pt")) + ".json"
    if not source_exists(json_path):
        raise CheckpointError(f"UniDepth config {json_path} does not exist")
    cfg = UniDepthConfig.from_unidepth_json(_read_json(json_path, "UniDepth config"))
    model = UniDepth(cfg)
    load_official_state_dict(model, bin_path if is_url(bin_path) else Path(bin_path))
    return model.eval()


def save_checkpoint(model: EgoMono4D, path: str | Path) -> tuple[Path, Path]:
    """Write `<path>.safetensors` (weights) and `<path>.json` (config); returns both paths."""
    from safetensors.torch import save_file

    base = Path(path)
    base = base.with_suffix("") if base.suffix in (".safetensors", ".json") else base
    weights, config = base.with_suffix(".safetensors"), base.with_suffix(".json")
    base.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(weights))
    config.write_text(json.dumps({"format": "egomono4d", "config": config_to_dict(model.cfg)}, indent=1))
    return weights, config


def load_checkpoint(path: str | Path, device: torch.device | str | None = None) -> EgoMono4D:
    """Rebuild an `EgoMono4D` saved by `save_checkpoint` (path or fsspec URL, with or without suffix)."""
    from .network import build_model

    base = _strip_suffix(path, (".safetensors", ".json"))
    weights, config = f"{base}.safetensors", f"{base}.json"
    if not is_url(base):
        weights, config = Path(weights), Path(config)
    raw = _read_json(config, "checkpoint config")
    try:
        cfg: EgoMono4DConfig = config_from_dict(raw["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint config {config} is malformed: {err}") from err
    model = build_model(cfg)
    load_official_state_dict(model, weights)
    return model.to(device) if device is not None else model


def load_released_checkpoint(
    path: str | Path, preset: str | EgoMono4DConfig = "vitl14"
) -> tuple[EgoMono4D, object | None, LoadReport]:
    """The released Lightning `.ckpt`: (EgoMono4D, GMFlow or None if absent, report of ignored keys)."""
    from .gmflow import GMFlow
    from .network import build_model

    model = build_model(preset, device="meta")  # filled by assignment: no random init of 500M parameters
    report = load_official_state_dict(model, path)
    flow = None
    if report.gmflow_state_dict is not None:
        try:
            flow = GMFlow.from_state_dict(report.gmflow_state_dict)
        except (ValueError, RuntimeError) as err:
            raise CheckpointError(f"GMFlow weights in {path} do not match GMFlow: {err}") from err
    return model, flow, report


@dataclass
class GMFlowChoice:
    """Which GMFlow `load_gmflow` took: `origin` is "weights" (the explicit GMFlow file) or
    "checkpoint" (`flow_predictor.model.*` of a released checkpoint); `source` the file/URL;
    `unused`: the checkpoint that was not consulted because explicit weights were given (or None)."""

    origin: Literal["weights", "checkpoint"]
    source: str
    tensors: int
    unused: str | None = None

    def describe(self) -> str:
        where = (f"GMFlow weights file {self.source}" if self.origin == "weights"
                 else f"the GMFlow of checkpoint {self.source} ({GMFLOW_PREFIX}*)")  # fmt: skip
        note = f"; checkpoint {self.unused} is not consulted for GMFlow" if self.unused else ""
        return f"GMFlow: using {where}, {self.tensors} tensors{note}"


def checkpoint_gmflow_state_dict(checkpoint: str | Path | Mapping) -> dict[str, Tensor] | None:
    """GMFlow's tensors (its own names) inside a released Lightning checkpoint, or None when it has none."""
    raw = read_state_dict(checkpoint) if isinstance(checkpoint, str | Path) else checkpoint
    if "state_dict" in raw and isinstance(raw["state_dict"], Mapping):
        raw = raw["state_dict"]
    found = {k[len(GMFLOW_PREFIX) :]: v for k, v in raw.items() if k.startswith(GMFLOW_PREFIX) and isinstance(v, Tensor)}
    return found or None


def load_gmflow(weights: str | Path | None = None, checkpoint: str | Path | None = None) -> tuple[object, GMFlowChoice]:
    """The GMFlow to compute flow with, and which one it is (also logged at INFO).

    `weights` (a GMFlow `.pth` / `.safetensors`, or a Lightning checkpoint holding GMFlow) wins
    when given; else the GMFlow inside `checkpoint` (the released EgoMono4D `.ckpt`, whose
    `flow_predictor.model.*` are the weights the model was trained with). Both may be fsspec
    URLs. Neither given, or a checkpoint without GMFlow → `CheckpointError` saying what to set.
    """
    from .gmflow import GMFlow

    if weights is not None:
        model = GMFlow.from_state_dict(weights if is_url(weights) else Path(weights))
        unused = None if checkpoint is None else str(checkpoint)
        choice = GMFlowChoice("weights", str(weights), len(model.state_dict()), unused)
    elif checkpoint is not None:
        state = checkpoint_gmflow_state_dict(checkpoint)
        if state is None:
            raise CheckpointError(
                f"checkpoint {checkpoint} holds no GMFlow weights ({GMFLOW_PREFIX}*): set flow.weights to the "
                "GMFlow file (gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth), or use flow.name='dis'"
            )
        try:
            model = GMFlow.from_state_dict(state)
        except ValueError as err:
            raise CheckpointError(f"GMFlow weights in {checkpoint} do not match GMFlow: {err}") from err
        choice = GMFlowChoice("checkpoint", str(checkpoint), len(state))
    else:
        raise CheckpointError("GMFlow needs weights: set flow.weights, or model.checkpoint to a released "
                              f"checkpoint that holds {GMFLOW_PREFIX}* tensors")  # fmt: skip
    log.info(choice.describe())
    return model, choice
