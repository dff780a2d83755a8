"""egomono4d.model: the EgoMono4D network (UniDepth V2 backbone, video adapters, confidence decoder,
Procrustes poses), the UniDepth prior, GMFlow, and loading of official checkpoints.

Public API: `build_model`, `load_official_state_dict`, `EgoMono4D`, `UniDepth`, `GMFlow`,
`WindowOutput`, `EgoMono4DConfig`, `get_config`. Heavy modules are imported lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

from .output import WindowOutput

_LAZY = {
    "build_model": ".network",
    "EgoMono4D": ".network",
    "EgoMono4DConfig": ".config",
    "get_config": ".config",
    "PRESETS": ".config",
    "UniDepth": ".unidepth",
    "UniDepthConfig": ".unidepth",
    "GMFlow": ".gmflow",
    "load_official_state_dict": ".loading",
    "load_unidepth": ".loading",
    "load_checkpoint": ".loading",
    "save_checkpoint": ".loading",
    "load_released_checkpoint": ".loading",
    "CheckpointError": ".loading",
}

__all__ = ["WindowOutput", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
