"""Reading weight files and comparing state dicts — shared by every loader of `egomono4d.model`.

Files are read without executing pickled code: `torch.load(weights_only=True)` or safetensors.
A source is a local path or an fsspec URL (`s3://bucket/ptr_all_350k.ckpt`, `gs://...`,
`https://...`); URLs are read whole into memory, credentials come from the environment /
fsspec config of the filesystem (never from the URL or the spec).
"""

from __future__ import annotations

import io
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path, PurePosixPath

import torch
from torch import Tensor


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: unreadable file, or names/shapes that do not match the model."""


def is_url(source: str | Path) -> bool:
    """True for an fsspec URL with a protocol other than `file://` (a `Path` is never a URL)."""
    return isinstance(source, str) and "://" in source and not source.startswith("file://")


def _local(source: str | Path) -> Path:
    return Path(source[len("file://") :]) if isinstance(source, str) and source.startswith("file://") else Path(source)


def source_exists(source: str | Path) -> bool:
    """Whether a local path or fsspec URL names an existing file (unreadable storage → CheckpointError)."""
    if not is_url(source):
        return _local(source).is_file()
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(source)
        return bool(fs.isfile(path))
    except (ImportError, ValueError) as err:  # e.g. s3fs not installed, unknown protocol
        raise CheckpointError(f"cannot open {source}: {err} (install the extra for its protocol, e.g. egomono4d[s3])") from err
    except OSError as err:
        raise CheckpointError(f"cannot reach {source}: {err}") from err


def read_bytes(source: str | Path) -> bytes:
    """The whole content of a local file or fsspec URL (CheckpointError naming it when unreadable)."""
    if not source_exists(source):
        raise CheckpointError(f"checkpoint file {source} does not exist")
    if not is_url(source):
        return _local(source).read_bytes()
    import fsspec

    try:
        with fsspec.open(source, "rb") as handle:
            return handle.read()
    except OSError as err:
        raise CheckpointError(f"cannot read {source}: {err}") from err


def read_state_dict(path: str | Path) -> dict:
    """Raw mapping stored in a `.safetensors` or torch file (local path or fsspec URL), read
    without executing pickled code."""
    if not is_url(path):
        path = _local(path)
    if not source_exists(path):
        raise CheckpointError(f"checkpoint file {path} does not exist")
    suffix = PurePosixPath(str(path).split("?")[0]).suffix
    if suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load as load_bytes
        from safetensors.torch import load_file

        try:
            return load_bytes(read_bytes(path)) if is_url(path) else load_file(str(path))
        except (SafetensorError, OSError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"cannot read safetensors file {path}: {err}") from err
    try:
        handle = io.BytesIO(read_bytes(path)) if is_url(path) else path
        data = torch.load(handle, map_location="cpu", weights_only=True)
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
