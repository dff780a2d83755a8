"""Binary little-endian PLY point clouds: x y z (float32), red green blue (uint8), optional scalars.

`write_ply` takes flat arrays; `read_ply` reads back any file written here (and any binary
little-endian vertex-only PLY with float/uchar properties).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_PLY_TYPES = {
    "float": np.float32, "float32": np.float32, "double": np.float64, "float64": np.float64,
    "uchar": np.uint8, "uint8": np.uint8, "char": np.int8, "int8": np.int8,
    "ushort": np.uint16, "uint16": np.uint16, "short": np.int16, "int16": np.int16,
    "uint": np.uint32, "uint32": np.uint32, "int": np.int32, "int32": np.int32,
}  # fmt: skip


def write_ply(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    scalars: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write (N, 3) points, optional (N, 3) uint8 RGB and named (N,) float32 scalars as a PLY."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    fields: list[tuple[str, type]] = [("x", np.float32), ("y", np.float32), ("z", np.float32)]
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if len(colors) != n:
            raise ValueError(f"write_ply: {len(colors)} colours for {n} points")
        fields += [("red", np.uint8), ("green", np.uint8), ("blue", np.uint8)]
    scalars = dict(scalars or {})
    for name, values in scalars.items():
        if np.asarray(values).reshape(-1).shape != (n,):
            raise ValueError(f"write_ply: scalar {name!r} has {np.asarray(values).size} values for {n} points")
        fields.append((name, np.float32))
    record = np.empty(n, dtype=[(name, np.dtype(t).newbyteorder("<")) for name, t in fields])
    record["x"], record["y"], record["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        record["red"], record["green"], record["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    for name, values in scalars.items():
        record[name] = np.asarray(values, dtype=np.float32).reshape(-1)
    ply_name = {np.float32: "float", np.uint8: "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by egomono4d", f"element vertex {n}"]
    header += [f"property {ply_name[t]} {name}" for name, t in fields]
    header.append("end_header")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(record.tobytes())
    return path


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a binary little-endian vertex PLY → {"points": (N, 3), "colors": (N, 3) uint8 if any, scalars}."""
    data = Path(path).read_bytes()
    marker = b"end_header\n"
    end = data.find(marker)
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary_little_endian PLY is supported")
    count, props = 0, []
    for line in header:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[:1] == ["element"]:
            raise ValueError(f"{path}: element {words[1]!r} not supported (vertex-only PLY)")
        elif words[:1] == ["property"]:
            if words[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: property type {words[1]!r} not supported")
            props.append((words[2], np.dtype(_PLY_TYPES[words[1]]).newbyteorder("<")))
    record = np.frombuffer(data, dtype=np.dtype(props), count=count, offset=end + len(marker))
    out: dict[str, np.ndarray] = {"points": np.stack([record["x"], record["y"], record["z"]], -1)}
    names = [name for name, _ in props]
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([record["red"], record["green"], record["blue"]], -1)
    for name in names:
        if name not in {"x", "y", "z", "red", "green", "blue"}:
            out[name] = np.array(record[name])
    return out
