"""The webdataset clip-sample codec: write clips into tar shards, read them back validated.

One sample = one clip with a unique key. Members of a sample (docs/formats.md):
    {key}.json              metadata (fps, source_video, start_frame, optional pixel intrinsics)
    {key}.mp4               frames as a video, or
    {key}.0000.jpg, ...     ordered image members (jpg/jpeg/png), indices 0..T-1
    {key}.depth.npy         optional (T, H, W) float32 z-depth in metres
    {key}.dynamic.npy       optional (T, H, W) bool/uint8 (0/1) hand-object masks, True = dynamic
    {key}.gt.npz            optional ground truth: extrinsics (T,4,4) c2w, depth, intrinsics

The reader does its own key-validated tar iteration (Ray Data's `read_webdataset` silently
mixes samples whose members are not adjacent): it lists the tar's headers first, groups
members by key, and turns each group into a `Clip` or a `ClipFailure` with a reason.
A file that is not a tar, or a truncated tar, raises `ShardFormatError`.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO

import cv2
import numpy as np

from egomono4d.io.clip import Clip, ClipFailure, ClipLimits, ClipValidationError
from egomono4d.io.decode import (  # noqa: F401  (re-exported: the codec's public names)
    DEFAULT_LIMITS,
    IMAGE_EXTENSIONS,
    KNOWN_SUFFIXES,
    VIDEO_EXTENSIONS,
    Resize,
    decode_clip,
)


class ShardFormatError(OSError):
    """The shard file itself is unreadable (not a tar, truncated): no clip of it can be trusted."""


def split_member_name(name: str) -> tuple[str, str]:
    """`dir/key.0001.jpg` -> (`dir/key`, `0001.jpg`): the key ends at the basename's first dot."""
    directory, base = os.path.split(name)
    if "." not in base:
        return name, ""
    stem, suffix = base.split(".", 1)
    return (f"{directory}/{stem}" if directory else stem), suffix


# ----------------------------------------------------------------------------- writing


def encode_frames(frames: np.ndarray, image_format: str = "jpg", quality: int = 95) -> list[bytes]:
    """(T, H, W, 3) uint8 RGB -> one encoded image per frame."""
    ext = "." + ("jpg" if image_format == "jpeg" else image_format)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    out = []
    for t, frame in enumerate(frames):
        ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise ValueError(f"frames[{t}]: could not encode as {image_format}")
        out.append(buf.tobytes())
    return out


def encode_video_mp4(frames: np.ndarray, fps: float) -> bytes:
    """(T, H, W, 3) uint8 RGB -> mp4 bytes (OpenCV `mp4v`; lossy)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "clip.mp4")
        h, w = frames.shape[1:3]
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not writer.isOpened():
            raise RuntimeError("OpenCV could not open an mp4v VideoWriter")
        for frame in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
        writer.release()
        with open(path, "rb") as f:
            return f.read()


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def clip_members(clip: Clip, frame_format: str = "jpg", quality: int = 95) -> list[tuple[str, bytes]]:
    """The ordered (member name, bytes) list of one clip sample."""
    if "." in os.path.basename(clip.key) or not clip.key:
        raise ValueError(f"clip key {clip.key!r}: must be non-empty and contain no '.' in its basename")
    frames = np.asarray(clip.frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"clip {clip.key}: frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    members = [(f"{clip.key}.json", json.dumps(clip.metadata.to_json_dict(), sort_keys=True).encode())]
    if frame_format == "mp4":
        members.append((f"{clip.key}.mp4", encode_video_mp4(frames, clip.metadata.fps)))
    elif frame_format in IMAGE_EXTENSIONS:
        for t, data in enumerate(encode_frames(frames, frame_format, quality)):
            members.append((f"{clip.key}.{t:04d}.{frame_format}", data))
    else:
        raise ValueError(f"frame_format {frame_format!r}: expected one of jpg, jpeg, png, mp4")
    if clip.depth is not None:
        members.append((f"{clip.key}.depth.npy", _npy_bytes(np.asarray(clip.depth, dtype=np.float32))))
    if clip.dynamic is not None:
        members.append((f"{clip.key}.dynamic.npy", _npy_bytes(np.asarray(clip.dynamic, dtype=bool))))
    if clip.ground_truth is not None:
        gt = {k: np.asarray(v) for k, v in vars(clip.ground_truth).items() if v is not None}
        buf = io.BytesIO()
        np.savez(buf, **gt)
        members.append((f"{clip.key}.gt.npz", buf.getvalue()))
    return members


def add_tar_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    """Add one regular-file member with deterministic header fields."""
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))


def write_clip_sample(tar: tarfile.TarFile, clip: Clip, frame_format: str = "jpg", quality: int = 95) -> int:
    """Append one clip sample (adjacent members) to an open tar; returns bytes written."""
    members = clip_members(clip, frame_format, quality)
    for name, data in members:
        add_tar_member(tar, name, data)
    return sum(len(d) for _, d in members)


class ClipShardWriter:
    """Write clips into one tar shard at a local path or fsspec URL.

    Written to `<path>.tmp` and renamed on close, so a shard is either complete or absent.

        with ClipShardWriter("shards/train-000000.tar") as w:
            w.write(clip)
    """

    def __init__(self, url: str, frame_format: str = "jpg", quality: int = 95):
        import fsspec

        self.url = url
        self.frame_format = frame_format
        self.quality = quality
        self._fs, self._path = fsspec.core.url_to_fs(url)
        parent = os.path.dirname(self._path)
        if parent:
            self._fs.makedirs(parent, exist_ok=True)
        self._tmp = self._path + ".tmp"
        self._file = self._fs.open(self._tmp, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.USTAR_FORMAT)
        self._keys: set[str] = set()
        self.num_clips = 0

    def write(self, clip: Clip) -> None:
        if clip.key in self._keys:
            raise ValueError(f"clip key {clip.key!r} already written to {self.url}")
        self._keys.add(clip.key)
        write_clip_sample(self._tar, clip, self.frame_format, self.quality)
        self.num_clips += 1

    def close(self) -> None:
        if self._tar is None:
            return
        self._tar.close()
        self._file.close()
        self._tar = None
        self._fs.mv(self._tmp, self._path)

    def abort(self) -> None:
        if self._tar is not None:
            self._file.close()
            self._tar = None
            self._fs.rm(self._tmp)

    def __enter__(self) -> ClipShardWriter:
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------- reading


@dataclass
class SampleListing:
    """One key's members as found in the tar headers (not yet read)."""

    key: str
    members: list[tarfile.TarInfo]
    error: str | None = None


def list_samples(
    fileobj: IO[bytes], *, source: str = "shard", limits: ClipLimits = DEFAULT_LIMITS
) -> tuple[tarfile.TarFile, list[SampleListing]]:
    """Read a tar's headers and group its members by key, flagging structural problems.

    Raises `ShardFormatError` when the file is not a tar, is truncated (a member's data
    runs past the end of the file) or has more than `limits.max_members_per_shard` members
    (counted while reading the headers, before the listing grows past it).
    """
    try:
        fileobj.seek(0, os.SEEK_END)
        size = fileobj.tell()
        fileobj.seek(0)
    except (OSError, AttributeError) as exc:
        raise ShardFormatError(f"{source}: shard file must be seekable ({exc})") from exc
    if size == 0:
        raise ShardFormatError(f"{source}: empty file, not a tar archive")
    try:
        tar = tarfile.open(fileobj=fileobj, mode="r:")
        infos = []
        while True:
            info = tar.next()
            if info is None:
                break
            infos.append(info)
            if len(infos) > limits.max_members_per_shard:
                raise ShardFormatError(
                    f"{source}: more than max_members_per_shard={limits.max_members_per_shard} tar members"
                )
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ShardFormatError(f"{source}: not a readable tar archive ({type(exc).__name__}: {exc})") from exc
    if not infos:
        raise ShardFormatError(f"{source}: no members found, not a tar archive (or an empty one)")
    for info in infos:
        if info.isfile() and info.offset_data + info.size > size:
            raise ShardFormatError(
                f"{source}: truncated tar: member {info.name} needs bytes up to "
                f"{info.offset_data + info.size} but the file has {size}"
            )
    groups: list[SampleListing] = []
    index: dict[str, SampleListing] = {}
    for info in infos:
        if not info.isfile():
            continue
        key, _suffix = split_member_name(info.name)
        current = groups[-1] if groups else None
        if current is not None and current.key == key:
            current.members.append(info)
            continue
        if key in index:
            index[key].error = index[key].error or (
                f"members of key {key!r} are not adjacent in the tar (found {info.name} after other keys)"
            )
            index[key].members.append(info)
            continue
        listing = SampleListing(key=key, members=[info])
        index[key] = listing
        groups.append(listing)
    return tar, groups


def iter_shard(
    fileobj: IO[bytes], limits: ClipLimits = DEFAULT_LIMITS, *, source: str = "shard"
) -> Iterator[Clip | ClipFailure]:
    """Yield one validated `Clip` or `ClipFailure` per key of a tar shard, in tar order.

    Raises `ShardFormatError` (before yielding anything) when the file is not a tar or is truncated.
    """
    tar, listings = list_samples(fileobj, source=source, limits=limits)
    for listing in listings:
        if listing.error:
            yield ClipFailure(listing.key, listing.error)
            continue
        members: dict[str, bytes] = {}
        try:
            for info in listing.members:
                _, suffix = split_member_name(info.name)
                if suffix in members:
                    raise ClipValidationError(f"{info.name}: duplicate member")
                if info.size > limits.max_member_bytes:
                    raise ClipValidationError(
                        f"{info.name}: {info.size} bytes exceeds max_member_bytes={limits.max_member_bytes}",
                        member=info.name,
                    )
                handle = tar.extractfile(info)
                members[suffix] = handle.read() if handle is not None else b""
            yield decode_clip(listing.key, members, limits)
        except ClipValidationError as exc:
            yield ClipFailure.from_exception(listing.key, exc)
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ShardFormatError(f"{source}: error reading members of {listing.key}: {exc}") from exc


def read_shard(url: str, limits: ClipLimits = DEFAULT_LIMITS) -> Iterator[Clip | ClipFailure]:
    """`iter_shard` over a local path or fsspec URL."""
    import fsspec

    try:
        f = fsspec.open(url, "rb").open()
    except FileNotFoundError as exc:
        raise ShardFormatError(f"{url}: shard not found") from exc
    try:
        yield from iter_shard(f, limits, source=url)
    finally:
        f.close()


# ----------------------------------------------------------------------------- random access (parallel decode)


@dataclass(frozen=True)
class SampleRef:
    """Where one sample's members lie in a shard: (suffix, data offset, size) each, or the
    structural error that already fails the clip. Small and picklable: a shard's listing is
    read once, then each clip is read and decoded independently (in parallel)."""

    key: str
    members: tuple[tuple[str, int, int], ...]
    error: str | None = None


def list_shard(url: str, limits: ClipLimits = DEFAULT_LIMITS) -> list[SampleRef]:
    """The samples of a shard (headers only). Raises `ShardFormatError` (not a tar, truncated, missing,
    more than `limits.max_members_per_shard` members)."""
    import fsspec

    try:
        f = fsspec.open(url, "rb").open()
    except FileNotFoundError as exc:
        raise ShardFormatError(f"{url}: shard not found") from exc
    try:
        _tar, listings = list_samples(f, source=url, limits=limits)
    finally:
        f.close()
    refs = []
    for listing in listings:
        error = listing.error
        members = []
        seen: set[str] = set()
        for info in listing.members:
            _, suffix = split_member_name(info.name)
            if suffix in seen and error is None:
                error = f"{info.name}: duplicate member"
            seen.add(suffix)
            members.append((suffix, int(info.offset_data), int(info.size)))
        refs.append(SampleRef(listing.key, tuple(members), error))
    return refs


def load_sample(
    url: str,
    ref: SampleRef,
    limits: ClipLimits = DEFAULT_LIMITS,
    *,
    resize: Resize | None = None,
    depth_required: bool = False,
) -> Clip:
    """Read and decode one sample of a shard by its byte ranges (`decode_clip` for `resize` and
    `depth_required`). Raises `ClipValidationError` naming the member (also for any decoder error)."""
    import fsspec

    if ref.error:
        raise ClipValidationError(ref.error, member=ref.key)
    members: dict[str, bytes] = {}
    with fsspec.open(url, "rb") as f:
        for suffix, offset, size in ref.members:
            if size > limits.max_member_bytes:
                raise ClipValidationError(
                    f"{ref.key}.{suffix}: {size} bytes exceeds max_member_bytes={limits.max_member_bytes}",
                    member=f"{ref.key}.{suffix}",
                )
            f.seek(offset)
            data = f.read(size)
            if len(data) != size:
                raise ShardFormatError(f"{url}: truncated member {ref.key}.{suffix}")
            members[suffix] = data
    return decode_clip(ref.key, members, limits, resize=resize, depth_required=depth_required)
