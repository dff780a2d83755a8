"""Sizes from headers, before anything is decoded: images (PNG, JPEG), `.npy` arrays, `.npz` archives.

A decoder bomb (a 60-byte PNG declaring 100,000 x 100,000 pixels, a zip member declaring
gigabytes) is refused from these numbers, so nothing is allocated for it. Each function raises
`ClipValidationError` naming the member.
"""

from __future__ import annotations

import io
import struct
import zipfile

import numpy as np

from egomono4d.io.failures import ClipValidationError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers carrying the image size (baseline, progressive, lossless, ...)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_size(data: bytes, member: str) -> tuple[int, int]:
    """(width, height) declared by a PNG or JPEG header. Raises `ClipValidationError` for an empty,
    truncated or unknown image (nothing is decoded)."""
    if len(data) == 0:
        raise ClipValidationError(f"{member}: undecodable image: empty (0 bytes)", member=member)
    if data[:8] == _PNG_MAGIC:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ClipValidationError(f"{member}: undecodable image: truncated PNG header", member=member)
        width, height = struct.unpack(">II", data[16:24])
        return int(width), int(height)
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data, member)
    raise ClipValidationError(f"{member}: undecodable image: not a PNG or JPEG (header {data[:8]!r})", member=member)


def _jpeg_size(data: bytes, member: str) -> tuple[int, int]:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ClipValidationError(f"{member}: undecodable image: corrupt JPEG (bad marker at byte {i})", member=member)
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF:
            if i + 9 > n:
                break
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(width), int(height)
        if marker == 0xD9 or length < 2:
            break
        i += 2 + length
    raise ClipValidationError(f"{member}: undecodable image: truncated JPEG (no frame header with the image size)", member=member)


def npy_header(data: bytes, member: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of a `.npy` file from its header; checks that the data the header promises is there."""
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    except Exception as exc:
        raise ClipValidationError(f"{member}: not a readable .npy array ({exc})", member=member) from exc
    if dtype.hasobject:
        raise ClipValidationError(f"{member}: object arrays are not allowed", member=member)
    need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    have = len(data) - buf.tell()
    if have < need:
        raise ClipValidationError(
            f"{member}: header declares {shape} {dtype} ({need} bytes) but only {have} bytes follow", member=member
        )
    return tuple(int(s) for s in shape), dtype


def npz_members(data: bytes, member: str, max_bytes: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{array name: (shape, dtype)} of a `.npz` archive, read from the zip directory and each array's
    header only. Raises when the declared decompressed total exceeds `max_bytes` (checked before any
    member is inflated)."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except Exception as exc:
        raise ClipValidationError(f"{member}: not a readable .npz archive ({exc})", member=member) from exc
    total = sum(int(i.file_size) for i in infos)
    if total > max_bytes:
        raise ClipValidationError(
            f"{member}: decompresses to {total} bytes, exceeds max_npz_bytes={max_bytes}", member=member
        )
    out = {}
    for info in infos:
        name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        try:
            with zf.open(info) as f:
                head = f.read(4096)
            buf = io.BytesIO(head)
            version = np.lib.format.read_magic(buf)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _fortran, dtype = read(buf)
            shape = tuple(int(s) for s in shape)
        except Exception as exc:
            raise ClipValidationError(f"{member}: array {name!r} has no readable .npy header ({exc})",
                                      member=member) from exc
        out[name] = (shape, dtype)
    return out
