"""Reading weight files and comparing state dicts — shared by every loader of `egomono4d.model`.

Files are read without executing pickled code: `torch.load(weights_only=True)` or safetensors.
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: unreadable file, or names/shapes that do not match the model."""


def read_state_dict(path: str | Path) -> dict:
    """Raw mapping stored in a `.safetensors` or torch file, read without executing pickled code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"cannot read safetensors file {path}: {err}") from err
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"refusing {path}: it needs code to unpickle or is not a torch file ({err})"
        ) from err
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError) as err:
        raise CheckpointError(f"cannot read checkpoint {path} (malformed or truncated): {err}") from err
    if not isinstance(data, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(data).__name__}, not a state dict")
    return dict(data)


def state_dict_mismatches(
    expected: Mapping[str, Tensor], given: Mapping[str, object]
) -> tuple[list[str], list[str], list[str]]:
    """(missing, unexpected, mis-shaped) keys of `given` against `expected`, each sorted; a value
    of `given` that is not a tensor counts as mis-shaped."""
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    misshaped = sorted(
        k
        for k in set(expected) & set(given)
        if not isinstance(given[k], Tensor) or tuple(given[k].shape) != tuple(expected[k].shape)
    )
    return missing, unexpected, misshaped
