"""Decode one clip sample's members into a validated `Clip`, with memory bounded by the limits.

Order (nothing is allocated for a clip before its sizes are known and accepted):
1. member sizes (`max_member_bytes`), the JSON metadata (fps range, intrinsics finite);
2. every frame's size from its header (PNG IHDR / JPEG SOF, or the video's declared size and
   frame count): equal sizes, `min/max_side`, `min/max_frames`, and T*H*W*3 <= `max_decoded_bytes`;
3. intrinsics values against the frame size (`egomono4d.io.validate`);
4. ONE (T, h, w, 3) uint8 array is allocated at the output resolution (`resize(native_hw)` ->
   `Preprocessing`, or native) and each frame is decoded and written into it (one native frame in
   memory at a time);
5. `.npy` members checked from their headers (shape, dtype) before loading, `.npz` by its
   declared decompressed size (`max_npz_bytes`); depth values checked (`validate_depth`).
Any error of any decoder (OpenCV, zlib, numpy) becomes a `ClipValidationError` naming
`<key>.<member>`: the clip fails alone, with a one-line reason.
"""

from __future__ import annotations

import io
import json
import os
import re
import tempfile
from collections.abc import Callable

import cv2
import numpy as np

from egomono4d.io.clip import (
    CLIP_BYTES_PER_PIXEL_FRAME,
    Clip,
    ClipLimits,
    ClipMetadata,
    GroundTruth,
    clip_memory_bytes,
)
from egomono4d.io.failures import ClipValidationError, describe_error
from egomono4d.io.headers import image_size, npy_header, npz_members
from egomono4d.io.validate import validate_depth, validate_intrinsics

IMAGE_EXTENSIONS = ("jpg", "jpeg", "png")
VIDEO_EXTENSIONS = ("mp4",)
KNOWN_SUFFIXES = ("json", "depth.npy", "dynamic.npy", "gt.npz", *VIDEO_EXTENSIONS)
FRAME_RE = re.compile(r"^(\d+)\.(jpg|jpeg|png)$")
DEFAULT_LIMITS = ClipLimits()

Resize = Callable[[tuple[int, int]], object]  # native (H, W) -> egomono4d.io.preprocess.Preprocessing


class _Where:
    """The member being decoded (named in the error of any decoder)."""

    def __init__(self, key: str):
        self.member = key


def decode_clip(
    key: str,
    members: dict[str, bytes],
    limits: ClipLimits = DEFAULT_LIMITS,
    *,
    resize: Resize | None = None,
    depth_required: bool = False,
) -> Clip:
    """Turn one sample's members ({suffix: bytes}) into a validated `Clip` (module doc for the order).

    resize: native (H, W) -> `Preprocessing`; when given, frames, depth, dynamic masks and
    `clip.intrinsics` are at its output resolution. depth_required: the clip fails without a valid
    depth on every frame (depth.source: provided). Raises `ClipValidationError` naming the member.
    """
    where = _Where(key)
    try:
        return _decode(key, members, limits, resize, depth_required, where)
    except ClipValidationError:
        raise
    except Exception as exc:  # every decoder's own error is this clip's failure
        raise ClipValidationError(f"{where.member}: {describe_error(exc)}", member=where.member) from exc


def _fail(member: str, problem: str) -> ClipValidationError:
    return ClipValidationError(f"{member}: {problem}", member=member)


def _decode(key, members, limits, resize, depth_required, where) -> Clip:
    for suffix, data in members.items():
        if len(data) > limits.max_member_bytes:
            raise _fail(f"{key}.{suffix}", f"{len(data)} bytes exceeds max_member_bytes={limits.max_member_bytes}")
    if "json" not in members:
        raise _fail(key, f"missing {key}.json metadata member")
    where.member = f"{key}.json"
    try:
        meta_obj = json.loads(members["json"].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(where.member, f"not valid JSON ({exc})") from exc
    metadata = ClipMetadata.from_json_dict(meta_obj, member=where.member, limits=limits)

    frame_members: dict[int, str] = {}
    videos = [s for s in members if s in VIDEO_EXTENSIONS]
    unknown = []
    for suffix in members:
        m = FRAME_RE.match(suffix)
        if m:
            index = int(m.group(1))
            if index in frame_members:
                raise _fail(key, f"duplicate frame {index} ({key}.{frame_members[index]} and {key}.{suffix})")
            frame_members[index] = suffix
        elif suffix not in KNOWN_SUFFIXES:
            unknown.append(suffix)
    if unknown:
        raise _fail(key, f"unknown members {[f'{key}.{u}' for u in sorted(unknown)]}")
    if videos and frame_members:
        raise _fail(key, f"has both a video ({key}.{videos[0]}) and image frames")
    if not videos and not frame_members:
        raise _fail(key, f"empty clip (no frames: neither {key}.mp4 nor {key}.0000.jpg ...)")

    if videos:
        where.member = f"{key}.{videos[0]}"
        frames, native_hw, pre = _decode_video(members[videos[0]], where.member, key, limits, resize, metadata)
    else:
        frames, native_hw, pre = _decode_images(key, members, frame_members, limits, resize, metadata, where)
    T = int(frames.shape[0])
    H, W = native_hw

    intrinsics = None
    if metadata.intrinsics is not None:
        intrinsics = np.asarray(metadata.intrinsics, dtype=np.float64)
        if pre is not None:
            intrinsics = np.asarray(pre.intrinsics(intrinsics, native_hw), dtype=np.float64)

    depth = None
    where.member = f"{key}.depth.npy"
    if "depth.npy" in members:
        raw = _load_npy_checked(members["depth.npy"], where.member, (T, H, W), kind="float")
        raw = validate_depth(raw, where.member, required=depth_required)
        if pre is not None:
            h, w = frames.shape[1:3]
            depth = np.empty((T, h, w), np.float32)
            for t in range(T):
                depth[t] = pre.depth(raw[t])
        else:
            depth = raw
    elif depth_required:
        raise _fail(key, f"depth.source='provided' but {key}.depth.npy is missing")

    dynamic = None
    where.member = f"{key}.dynamic.npy"
    if "dynamic.npy" in members:
        mask = _load_dynamic_masks(members["dynamic.npy"], where.member, (T, H, W))
        if pre is not None:
            dynamic = np.stack([pre.mask(m) for m in mask])
        else:
            dynamic = mask

    gt = None
    where.member = f"{key}.gt.npz"
    if "gt.npz" in members:
        gt = _load_ground_truth(members["gt.npz"], where.member, (T, H, W), limits)
    return Clip(key=key, frames=frames, metadata=metadata, depth=depth, ground_truth=gt, dynamic=dynamic,
                intrinsics=intrinsics, native_hw=(H, W))


def _check_size(key: str, member: str, T: int, H: int, W: int, limits: ClipLimits) -> None:
    if T < limits.min_frames:
        raise _fail(key, f"{T} frames is fewer than min_frames={limits.min_frames}")
    if T > limits.max_frames:
        raise _fail(key, f"{T} frames exceeds max_frames={limits.max_frames}")
    if min(H, W) < limits.min_side or max(H, W) > limits.max_side:
        raise _fail(member, f"frame size {W}x{H} (WxH) outside [min_side={limits.min_side}, "
                            f"max_side={limits.max_side}]")
    decoded = T * H * W * 3
    if decoded > limits.max_decoded_bytes:
        raise _fail(key, f"{T} frames of {W}x{H} decode to {decoded} bytes, exceeds "
                         f"max_decoded_bytes={limits.max_decoded_bytes} (refused before decoding)")


def _plan(native_hw, T, resize, metadata, key, limits):
    """Validate intrinsics for the native size; the preprocessing and the ONE output array."""
    if metadata.intrinsics is not None:
        validate_intrinsics(metadata.intrinsics, native_hw, f"{key}.json", limits)
    pre = resize(native_hw) if resize is not None else None
    if pre is not None and getattr(pre, "name", None) == "native":
        pre = None
    h, w = pre.output_hw(native_hw) if pre is not None else native_hw
    need = clip_memory_bytes(T, h, w)
    if need > limits.max_clip_memory_bytes:
        raise _fail(key, f"{T} frames at {int(w)}x{int(h)} (WxH, the model's resolution) need about "
                         f"{need / 1024**3:.1f} GiB in the clip's stages ({CLIP_BYTES_PER_PIXEL_FRAME} bytes per "
                         f"pixel per frame), exceeds max_clip_memory_bytes={limits.max_clip_memory_bytes} "
                         f"({limits.max_clip_memory_bytes / 1024**3:.1f} GiB): at most "
                         f"{limits.max_clip_memory_bytes // max(1, clip_memory_bytes(1, h, w))} frames fit; split "
                         f"the clip or lower the resolution (refused before decoding)")
    return pre, np.empty((T, int(h), int(w), 3), np.uint8)


def _store(out: np.ndarray, t: int, bgr: np.ndarray, pre) -> None:
    if pre is not None:
        bgr = pre.image(bgr)
    cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[t])


def _decode_images(key, members, frame_members, limits, resize, metadata, where):
    count = len(frame_members)
    if count > limits.max_frames:
        raise _fail(key, f"{count} frames exceeds max_frames={limits.max_frames}")
    missing = sorted(set(range(count)) - set(frame_members))
    if missing:
        raise _fail(key, f"missing frames {missing[:10]} (frame indices must be 0..T-1; found "
                         f"{sorted(frame_members)[:10]}...)")
    sizes = []
    for t in range(count):
        where.member = f"{key}.{frame_members[t]}"
        sizes.append(image_size(members[frame_members[t]], where.member))
    W, H = sizes[0]
    for t, (w, h) in enumerate(sizes):
        if (w, h) != (W, H):
            raise _fail(key, f"mismatched frame sizes: frame 0 is {W}x{H}, frame {t} is {w}x{h} (WxH)")
    _check_size(key, f"{key}.{frame_members[0]}", count, H, W, limits)
    where.member = key  # a refusal of the resize plan is the clip's, not one frame's
    pre, out = _plan((H, W), count, resize, metadata, key, limits)
    for t in range(count):
        where.member = f"{key}.{frame_members[t]}"
        img = cv2.imdecode(np.frombuffer(members[frame_members[t]], np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise _fail(where.member, "undecodable image")
        if img.shape[:2] != (H, W):
            raise _fail(where.member, f"decoded size {img.shape[1]}x{img.shape[0]} differs from its header {W}x{H}")
        _store(out, t, img, pre)
    return out, (H, W), pre


def _decode_video(data, member, key, limits, resize, metadata):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "clip.mp4")
        with open(path, "wb") as f:
            f.write(data)
        cap = cv2.VideoCapture(path)
        try:
            if not cap.isOpened():
                raise _fail(member, "undecodable video")
            W = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            H = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            if W <= 0 or H <= 0:
                raise _fail(member, "undecodable video (no frame size in the container)")
            if declared > limits.max_frames:
                raise _fail(key, f"video declares {declared} frames, exceeds max_frames={limits.max_frames}")
            # the declared duration x size, before decoding; an unknown count grows from a small array
            _check_size(key, member, declared if declared > 0 else limits.min_frames, H, W, limits)
            T0 = declared if declared > 0 else min(64, limits.max_frames)
            pre, out = _plan((H, W), T0, resize, metadata, key, limits)
            n = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                if frame.shape[:2] != (H, W):
                    raise _fail(member, f"frame {n} is {frame.shape[1]}x{frame.shape[0]}, the container says {W}x{H}")
                if n >= limits.max_frames:
                    raise _fail(member, f"more than max_frames={limits.max_frames} frames")
                if (n + 1) * H * W * 3 > limits.max_decoded_bytes:
                    raise _fail(key, f"video decodes to more than max_decoded_bytes={limits.max_decoded_bytes}")
                if n >= out.shape[0]:
                    grown = np.empty((min(limits.max_frames, 2 * out.shape[0]), *out.shape[1:]), np.uint8)
                    grown[:n] = out[:n]
                    out = grown
                _store(out, n, frame, pre)
                n += 1
        finally:
            cap.release()
    if n == 0:
        raise _fail(member, "undecodable video (no frame could be read)")
    if n < limits.min_frames:
        raise _fail(key, f"{n} frames is fewer than min_frames={limits.min_frames}")
    return (out if n == out.shape[0] else np.ascontiguousarray(out[:n])), (H, W), pre


def _load_npy_checked(data: bytes, member: str, shape: tuple[int, ...], *, kind: str) -> np.ndarray:
    got, dtype = npy_header(data, member)
    if got != tuple(shape):
        raise _fail(member, f"shape {got} does not match frames (T,H,W)={tuple(shape)}")
    if kind == "float" and not np.issubdtype(dtype, np.floating):
        raise _fail(member, f"dtype {dtype} is not floating point (metres)")
    return np.load(io.BytesIO(data), allow_pickle=False)


def _load_dynamic_masks(data: bytes, member: str, shape: tuple[int, int, int]) -> np.ndarray:
    """`{key}.dynamic.npy`: (T, H, W) bool, or an integer array of 0/1 -> (T, H, W) bool."""
    got, dtype = npy_header(data, member)
    if got != shape:
        raise _fail(member, f"shape {got} does not match frames (T,H,W)={shape}")
    if dtype != np.dtype(bool) and not np.issubdtype(dtype, np.integer):
        raise _fail(member, f"dtype {dtype} is not bool or uint8 (0/1)")
    mask = np.load(io.BytesIO(data), allow_pickle=False)
    if mask.dtype == bool:
        return mask
    if mask.size and (mask.min() < 0 or mask.max() > 1):
        raise _fail(member, f"values must be 0 or 1 (True = dynamic), found {mask.min()}..{mask.max()}")
    return mask.astype(bool)


def _load_ground_truth(data: bytes, member: str, thw: tuple[int, int, int], limits: ClipLimits) -> GroundTruth:
    T, H, W = thw
    declared = npz_members(data, member, limits.max_npz_bytes)
    unknown = set(declared) - {"extrinsics", "depth", "intrinsics"}
    if unknown:
        raise _fail(member, f"unknown arrays {sorted(unknown)}")
    expected = {"extrinsics": [(T, 4, 4)], "depth": [(T, H, W)], "intrinsics": [(3, 3), (T, 3, 3)]}
    for name, (shape, _dtype) in declared.items():
        if shape not in expected[name]:
            want = " or ".join(str(s) for s in expected[name])
            raise _fail(member, f"{name} shape {shape}, expected {want}")
    npz = np.load(io.BytesIO(data), allow_pickle=False)
    arrays = {k: npz[k] for k in npz.files}
    gt = GroundTruth(**arrays)
    if gt.extrinsics is not None:
        E = np.asarray(gt.extrinsics, np.float64)
        if not np.isfinite(E).all() or not (np.abs(E[:, 3] - np.array([0, 0, 0, 1.0])) < 1e-6).all():
            raise _fail(member, "extrinsics must be finite 4x4 camera-to-world matrices with last row [0, 0, 0, 1]")
    if gt.intrinsics is not None:
        validate_intrinsics(gt.intrinsics, (H, W), f"{member} intrinsics", limits)
    if gt.depth is not None:
        gt.depth = validate_depth(np.asarray(gt.depth), f"{member} depth")
    return gt
