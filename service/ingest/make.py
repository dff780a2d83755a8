"""`shards make`: sequences → deterministic clip plan → webdataset clip shards, on Ray tasks.

The plan (which source frames make which clip, which clips go in which shard) depends only
on the inputs and the `IngestConfig`, so keys and shard names are the same on every run.
Each shard is written by one Ray task through the io codec (`egomono4d.io` —
`ClipShardWriter`, atomic rename), then a sidecar `<shard>.json` records its clips, counts
and plan hash; a rerun skips every shard whose tar and sidecar exist with the same hash.
`index.json` (written last) lists all shards with clip and frame counts and every problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from egomono4d.datasets.source import SourceVideo
from egomono4d.io.annotation import Annotation
from egomono4d.io.preprocess import Preprocessing
from service.ingest.sources import Sequence, UnreadableInput, read_depth, read_image, read_video_frames

INDEX_FILE = "index.json"


@dataclass(frozen=True)
class IngestConfig:
    """How sequences become clips and shards.

    clip_length: frames per clip (after subsampling); clip_stride: clip starts every this many
    subsampled frames (default = clip_length, no overlap); frame_step: keep every k-th source
    frame; target_fps: if set, frame_step = round(source fps / target_fps) per sequence;
    min_clip_frames: a shorter tail clip is dropped (capped at clip_length); target_shard_mb: aim for shards of about
    this size (estimated from one encoded frame); clips_per_shard overrides the estimate.
    """

    clip_length: int = 16
    clip_stride: int | None = None
    frame_step: int = 1
    target_fps: float | None = None
    min_clip_frames: int = 4
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    target_shard_mb: float = 256.0
    clips_per_shard: int | None = None
    frame_format: str = "jpg"
    jpeg_quality: int = 95
    shard_prefix: str = "clips"
    depth_units_per_metre: float = 1000.0

    def __post_init__(self) -> None:
        checks = [
            (self.clip_length >= 2, f"clip_length must be >= 2, got {self.clip_length}"),
            (self.clip_stride is None or self.clip_stride >= 1, f"clip_stride must be >= 1, got {self.clip_stride}"),
            (self.frame_step >= 1, f"frame_step must be >= 1, got {self.frame_step}"),
            (self.target_fps is None or self.target_fps > 0, f"target_fps must be > 0, got {self.target_fps}"),
            (self.min_clip_frames >= 2, f"min_clip_frames must be >= 2, got {self.min_clip_frames}"),
            (self.target_shard_mb > 0, f"target_shard_mb must be > 0, got {self.target_shard_mb}"),
            (self.clips_per_shard is None or self.clips_per_shard >= 1,
             f"clips_per_shard must be >= 1, got {self.clips_per_shard}"),
            (self.frame_format in ("jpg", "png", "mp4"), f"frame_format must be jpg, png or mp4, got {self.frame_format!r}"),
            (bool(self.shard_prefix) and "/" not in self.shard_prefix, f"shard_prefix {self.shard_prefix!r}: no '/'"),
        ]  # fmt: skip
        for ok, message in checks:
            if not ok:
                raise ValueError(f"shards make: {message}")

    def step_for(self, source_fps: float) -> int:
        if self.target_fps is None:
            return self.frame_step
        return max(1, round(source_fps / self.target_fps))


@dataclass
class ClipPlan:
    """One clip to write: key, its sequence, the positions of the frames it takes in the sequence
    (`indices`, 0-based) and their source frame numbers (`numbers`: from the file names where they have
    them, e.g. Epic-Kitchens `frame_0000015420.jpg` → 15420; else the positions)."""

    key: str
    sequence: str
    indices: list[int]
    fps: float
    numbers: list[int] = field(default_factory=list)
    # a dataset clip (service.ingest.datasets): its source video (read by position) and annotation
    source: SourceVideo | None = None
    annotation: Annotation | None = None

    def __post_init__(self) -> None:
        if not self.numbers:
            self.numbers = list(self.indices)

    @property
    def start_frame(self) -> int:
        return self.numbers[0]


@dataclass
class ShardPlan:
    name: str
    clips: list[ClipPlan]

    def digest(self, config: IngestConfig, sequences: dict[str, Sequence]) -> str:
        """Hash of everything that decides the shard's bytes (config, clips, source files)."""
        payload = {
            "config": _config_dict(config),
            "clips": [
                {"key": c.key, "indices": c.indices, "numbers": c.numbers, "fps": c.fps,
                 "source": [c.source.path] if c.source is not None else _source_names(sequences[c.sequence], c),
                 "annotation": None if c.annotation is None else c.annotation.to_json_dict()}
                for c in self.clips
            ],
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class IngestReport:
    """What a `shards make` run did."""

    output: str
    shards: list[dict]
    written: list[str]
    skipped: list[str]
    problems: list[str]
    seconds: float

    @property
    def num_clips(self) -> int:
        return sum(s["clips"] for s in self.shards)

    @property
    def num_frames(self) -> int:
        return sum(s["frames"] for s in self.shards)


def clip_key(sequence_name: str, first_index: int) -> str:
    """Deterministic, shard-safe key: the sequence path with '/' → '-', then the first source frame number
    (`P01/P01_01` starting at `frame_0000015420.jpg` → `P01-P01_01-0015420`)."""
    safe = "".join(c if c.isalnum() or c in "-_" else ("-" if c in "/\\" else "_") for c in sequence_name)
    return f"{safe}-{first_index:07d}"


def plan_clips(sequences: list[Sequence], config: IngestConfig, dropped: list[str] | None = None) -> list[ClipPlan]:
    """Cut every sequence into clips of `clip_length` subsampled frames (tail kept if long enough).

    dropped: if given, gets one message per tail clip dropped as shorter than `min_clip_frames`."""
    clips: list[ClipPlan] = []
    for seq in sequences:
        step = config.step_for(seq.fps)
        kept = list(range(0, seq.num_frames, step))
        stride = config.clip_stride or config.clip_length
        for start in range(0, len(kept), stride):
            indices = kept[start : start + config.clip_length]
            if len(indices) < min(config.min_clip_frames, config.clip_length):
                if dropped is not None:
                    dropped.append(f"{seq.name}: tail of {len(indices)} frames from position {indices[0] if indices else start} "
                                   f"< min_clip_frames={config.min_clip_frames}; dropped")  # fmt: skip
                break
            numbers = [seq.frame_number(i) for i in indices]
            clips.append(ClipPlan(clip_key(seq.name, numbers[0]), seq.name, indices, seq.fps / step, numbers))
            if start + config.clip_length >= len(kept):
                break
    keys = [c.key for c in clips]
    if len(set(keys)) != len(keys):
        raise ValueError("shards make: two clips got the same key (sequence names collide after sanitising)")
    return clips


def estimate_frame_bytes(sequences: list[Sequence], config: IngestConfig) -> int:
    """Bytes of one encoded frame (+ depth), from the first readable frame of the first sequence."""
    import cv2

    for seq in sequences:
        try:
            frame = read_image(seq.frames[0]) if seq.frames else read_video_frames(seq.video, [0]).get(0)
        except UnreadableInput:
            continue
        if frame is None:
            continue
        image = config.preprocessing.image(frame)
        _ok, buffer = cv2.imencode(".png" if config.frame_format == "png" else ".jpg", image[..., ::-1],
                                  [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])  # fmt: skip
        depth_bytes = image.shape[0] * image.shape[1] * 4 if seq.depth else 0
        return int(len(buffer) * 1.05) + depth_bytes + 1024
    return 100_000


def plan_shards(clips: list[ClipPlan], config: IngestConfig, frame_bytes: int) -> list[ShardPlan]:
    """Group consecutive clips into shards `<prefix>-000000.tar`, … of about `target_shard_mb`.

    Dataset clips (with a `source`) have their own lengths: a shard takes consecutive clips (sorted by
    key: a video's clips together) until their frames x `frame_bytes` reach the target."""
    if config.clips_per_shard is None and any(c.source is not None for c in clips):
        groups: list[list[ClipPlan]] = [[]]
        size = 0.0
        for clip in clips:
            clip_bytes = len(clip.indices) * frame_bytes
            if groups[-1] and size + clip_bytes > config.target_shard_mb * 1e6:
                groups.append([])
                size = 0.0
            groups[-1].append(clip)
            size += clip_bytes
        return [ShardPlan(f"{config.shard_prefix}-{i:06d}.tar", g) for i, g in enumerate(groups) if g]
    if config.clips_per_shard is not None:
        per_shard = config.clips_per_shard
    else:
        per_shard = max(1, math.floor(config.target_shard_mb * 1e6 / max(1, frame_bytes * config.clip_length)))
    return [
        ShardPlan(f"{config.shard_prefix}-{index:06d}.tar", clips[start : start + per_shard])
        for index, start in enumerate(range(0, len(clips), per_shard))
    ]


def write_shard(
    shard: ShardPlan, sequences: dict[str, Sequence], config: IngestConfig, output: str, digest: str
) -> dict:
    """Read, preprocess and write one shard (runs inside a Ray task); returns its sidecar record."""
    import fsspec

    from egomono4d.io.clip import Clip, ClipMetadata
    from egomono4d.io.shard_codec import ClipShardWriter

    problems: list[str] = []
    keys: list[str] = []
    frames_total = 0
    url = _join(output, shard.name)
    with ClipShardWriter(url, frame_format=config.frame_format, quality=config.jpeg_quality) as writer:
        for plan in shard.clips:
            if plan.source is not None:
                clip = _read_dataset_clip(plan, config, problems)
                source_video = plan.source.video_id
            else:
                clip = _read_clip(plan, sequences[plan.sequence], config, problems)
                source_video = str(sequences[plan.sequence].video or plan.sequence)
            if clip is None:
                continue
            frames, depth, K, extra = clip
            metadata = ClipMetadata(
                fps=plan.fps, source_video=source_video, start_frame=plan.start_frame, intrinsics=K, extra=extra,
                annotation=plan.annotation,
            )  # fmt: skip
            writer.write(Clip(key=plan.key, frames=frames, metadata=metadata, depth=depth))
            keys.append(plan.key)
            frames_total += len(frames)
    fs, path = fsspec.core.url_to_fs(url)
    record = {
        "name": shard.name, "clips": len(keys), "frames": frames_total, "bytes": int(fs.size(path)),
        "keys": keys, "digest": digest, "problems": problems,
    }  # fmt: skip
    _write_json(_join(output, shard.name[: -len(".tar")] + ".json"), record)
    return record


def make_shards(
    sequences: list[Sequence],
    config: IngestConfig,
    output: str,
    *,
    executor: str = "ray",
    problems: list[str] | None = None,
    log=print,
    clips: list[ClipPlan] | None = None,
    dataset: dict | None = None,
    progress: bool | None = None,
) -> IngestReport:
    """Plan and write all shards under `output` (local path or fsspec URL); skip finished ones.

    executor: "ray" (one task per shard on the current/local Ray cluster) or "local" (in-process).
    clips: an already made plan (a dataset's: `service.ingest.datasets`), instead of cutting `sequences`;
    dataset: what the dataset plan reported (`{"name", "counts", "issues"}`), stored in index.json.
    progress: a progress bar of shards written (None: only on a terminal).
    """
    from tqdm import tqdm

    started = time.perf_counter()
    problems = list(problems or [])
    by_name = {s.name: s for s in sequences}
    dropped_tails: list[str] = []
    if clips is None:
        clips = plan_clips(sequences, config, dropped=dropped_tails)
        frame_bytes = estimate_frame_bytes(sequences, config) if clips else 1
    else:
        frame_bytes = estimate_dataset_frame_bytes(clips, config) if clips else 1
    shards = plan_shards(clips, config, frame_bytes)
    digests = {s.name: s.digest(config, by_name) for s in shards}
    records: dict[str, dict] = {}
    todo: list[ShardPlan] = []
    for shard in shards:
        done = _finished_record(output, shard.name, digests[shard.name])
        if done is not None:
            records[shard.name] = done
        else:
            todo.append(shard)
    skipped = sorted(records)
    log(f"shards make: {len(sequences)} sequences, {len(clips)} clips, {len(shards)} shards "
        f"({len(skipped)} already done, {len(todo)} to write) -> {output}")  # fmt: skip
    if executor == "ray" and todo:
        import ray

        if not ray.is_initialized():
            raise RuntimeError("shards make: Ray is not initialised (call ray.init or use executor='local')")
        task = ray.remote(num_cpus=1, max_retries=2)(write_shard)
        pending = {}
        for shard in todo:
            needed = {c.sequence: by_name[c.sequence] for c in shard.clips if c.source is None}
            pending[task.remote(shard, needed, config, output, digests[shard.name])] = shard.name
        with tqdm(total=len(todo), desc="shards make", unit="shard", disable=_no_bar(progress)) as bar:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                name = pending.pop(ready[0])
                records[name] = ray.get(ready[0])
                bar.update(1)
                log(f"  wrote {name}: {records[name]['clips']} clips, {records[name]['frames']} frames "
                    f"({len(records)}/{len(shards)})")  # fmt: skip
    elif executor == "local":
        for shard in tqdm(todo, desc="shards make", unit="shard", disable=_no_bar(progress)):
            records[shard.name] = write_shard(shard, by_name, config, output, digests[shard.name])
            log(f"  wrote {shard.name}: {records[shard.name]['clips']} clips ({len(records)}/{len(shards)})")
    elif todo:
        raise ValueError(f"shards make: executor must be 'ray' or 'local', got {executor!r}")
    if dropped_tails:
        log(f"shards make: {len(dropped_tails)} tail clip(s) shorter than min_clip_frames={config.min_clip_frames} "
            "dropped (counted in index.json: dropped_short_tails)")  # fmt: skip
    ordered = [records[s.name] for s in shards]
    for record in ordered:
        problems.extend(record.get("problems", []))
    report = IngestReport(output, ordered, [s.name for s in todo], skipped, problems, time.perf_counter() - started)
    _write_json(
        _join(output, INDEX_FILE),
        {
            "config": _config_dict(config),
            "shards": [{k: r[k] for k in ("name", "clips", "frames", "bytes", "digest")} for r in ordered],
            "keys": {r["name"]: r["keys"] for r in ordered},
            "num_shards": len(ordered), "num_clips": report.num_clips, "num_frames": report.num_frames,
            "problems": problems,
            "dropped_short_tails": {"count": len(dropped_tails), "clips": dropped_tails},
            **({"dataset": dataset} if dataset is not None else {}),
        },
    )
    return report


def _no_bar(progress: bool | None) -> bool | None:
    """tqdm's `disable`: None = only on a terminal."""
    return None if progress is None else not progress


def estimate_dataset_frame_bytes(clips: list[ClipPlan], config: IngestConfig) -> int:
    """Bytes of one encoded frame (+ depth) of a dataset plan, from the first readable clip's first frame."""
    import cv2

    from egomono4d.datasets.source import read_source_depth, read_source_frames

    for clip in clips[:8]:
        frames, _ = read_source_frames(clip.source, clip.indices[:1])
        if not frames:
            continue
        image = config.preprocessing.image(next(iter(frames.values())))
        _ok, buffer = cv2.imencode(".png" if config.frame_format == "png" else ".jpg", image[..., ::-1],
                                  [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])  # fmt: skip
        has_depth = bool(clip.source.depth) and read_source_depth(clip.source, clip.indices[0]) is not None
        return int(len(buffer) * 1.05) + (image.shape[0] * image.shape[1] * 4 if has_depth else 0) + 1024
    return 100_000


def _read_dataset_clip(plan: ClipPlan, config: IngestConfig, problems: list[str]):
    """A dataset clip's (frames, depth | None, K | None, extra), or None (named in `problems`) when unreadable."""
    from egomono4d.datasets.source import read_source_depth, read_source_frames

    pre = config.preprocessing
    source = plan.source
    decoded, read_problems = read_source_frames(source, plan.indices)
    problems.extend(f"{plan.key}: {p}" for p in read_problems)
    native_hw = next((f.shape[:2] for f in decoded.values()), None)
    frames, depths, used = [], [], []
    for i in plan.indices:
        frame = decoded.get(i)
        if frame is None or frame.shape[:2] != native_hw:
            continue
        if source.depth:
            depth = read_source_depth(source, i)
            if depth is None or depth.shape != native_hw:
                problems.append(f"{plan.key}: {source.depth}/{source.depth_pattern % (i + source.first_number)}: "
                                "missing, unreadable or not the frame's size; frame skipped")  # fmt: skip
                continue
            depths.append(pre.depth(depth))
        frames.append(pre.image(frame))
        used.append(i)
    if len(frames) < min(config.min_clip_frames, len(plan.indices)):
        problems.append(f"{plan.key}: only {len(frames)} of {len(plan.indices)} frames readable "
                        f"(< min_clip_frames={config.min_clip_frames}); clip skipped")  # fmt: skip
        return None
    K0 = source.intrinsics_array()
    K = None if K0 is None else pre.intrinsics(K0, native_hw)
    # frame_indices: the source frames kept, in the dataset's numbering (`numbers`)
    number = dict(zip(plan.indices, plan.numbers))
    extra = {"frame_indices": [number[i] for i in used], "native_hw": list(native_hw),
             "preprocessing": pre.name, "sequence": source.video_id}  # fmt: skip
    if len(used) < len(plan.indices):
        extra["dropped_frames"] = [number[i] for i in plan.indices if i not in set(used)]
    return np.stack(frames), (np.stack(depths).astype(np.float32) if source.depth else None), K, extra


def _read_clip(plan: ClipPlan, seq: Sequence, config: IngestConfig, problems: list[str]):
    """(frames (T,H,W,3) uint8, depth (T,H,W) | None, K (3,3) | None, extra) or None when too few frames."""
    pre = config.preprocessing
    if seq.video is not None:
        try:
            decoded = read_video_frames(seq.video, plan.indices)
        except UnreadableInput as error:
            problems.append(f"{plan.key}: {error}")
            return None
        raw = [(i, decoded.get(i), f"{seq.video}#frame{i}") for i in plan.indices]
    else:
        raw = []
        for i in plan.indices:
            try:
                raw.append((i, read_image(seq.frames[i]), str(seq.frames[i])))
            except UnreadableInput as error:
                raw.append((i, None, str(seq.frames[i])))
                problems.append(str(error))
    native_hw = next((f.shape[:2] for _, f, _ in raw if f is not None), None)
    frames, depths, used, dropped = [], [], [], []
    for i, frame, name in raw:
        if frame is None:
            dropped.append(name)
            continue
        if frame.shape[:2] != native_hw:
            problems.append(f"{name}: size {frame.shape[1]}x{frame.shape[0]} differs from the clip's "
                            f"{native_hw[1]}x{native_hw[0]}; skipped")  # fmt: skip
            dropped.append(name)
            continue
        depth = None
        if seq.depth is not None:
            depth_path = seq.depth[i]
            try:
                if depth_path is None:
                    raise UnreadableInput(f"{name}: no depth file for this frame")
                depth = read_depth(depth_path, config.depth_units_per_metre)
                if depth.shape != native_hw:
                    raise UnreadableInput(f"{depth_path}: depth {depth.shape} does not match the frame {native_hw}")
            except UnreadableInput as error:
                problems.append(f"{error}; frame skipped")
                dropped.append(name)
                continue
            depths.append(pre.depth(depth))
        frames.append(pre.image(frame))
        used.append(i)
    if len(frames) < min(config.min_clip_frames, config.clip_length):
        problems.append(f"{plan.key}: only {len(frames)} readable frames (< min_clip_frames={config.min_clip_frames}); "
                        "clip skipped")  # fmt: skip
        return None
    K = None if seq.intrinsics is None else pre.intrinsics(seq.intrinsics, native_hw)
    # frame_indices: source frame numbers (file names' numbers, else positions) of the frames kept
    extra = {"frame_indices": [seq.frame_number(i) for i in used], "native_hw": list(native_hw),
             "preprocessing": pre.name, "sequence": seq.name}  # fmt: skip
    if dropped:
        extra["dropped_frames"] = dropped
    depth_array = np.stack(depths).astype(np.float32) if seq.depth is not None else None
    return np.stack(frames), depth_array, K, extra


def _source_names(seq: Sequence, clip: ClipPlan) -> list[str]:
    if seq.video is not None:
        return [str(seq.video)]
    return [seq.frames[i].name for i in clip.indices]


def _config_dict(config: IngestConfig) -> dict:
    return json.loads(json.dumps(asdict(config), default=str))


def _join(output: str, name: str) -> str:
    return output.rstrip("/") + "/" + name


def _write_json(url: str, data: dict) -> None:
    import fsspec

    fs, path = fsspec.core.url_to_fs(url)
    parent = path.rsplit("/", 1)[0]
    fs.makedirs(parent, exist_ok=True)
    tmp = path + ".tmp"
    with fs.open(tmp, "w") as handle:
        json.dump(data, handle, indent=1, sort_keys=True)
    fs.mv(tmp, path)


def _finished_record(output: str, shard_name: str, digest: str) -> dict | None:
    import fsspec

    fs, tar_path = fsspec.core.url_to_fs(_join(output, shard_name))
    sidecar = tar_path[: -len(".tar")] + ".json"
    if not (fs.exists(tar_path) and fs.exists(sidecar)):
        return None
    try:
        with fs.open(sidecar, "r") as handle:
            record = json.load(handle)
    except (OSError, json.JSONDecodeError):
        return None
    return record if record.get("digest") == digest else None


def read_index(output: str | Path) -> dict:
    """The `index.json` of a shard folder."""
    import fsspec

    with fsspec.open(_join(str(output), INDEX_FILE), "r") as handle:
        return json.load(handle)
