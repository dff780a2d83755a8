"""`--dry-run`: the run minus the work. Everything the run would refuse, the dry run refuses with the same
message and exit code (`service.cli.exit_codes`), and starts nothing (no Ray, nothing written):

    preflight      inputs that are not clip shards (a video, a frame folder: the `shards make` command to
                   run), an output that holds another spec's results (the sink's own spec-hash check) — the
                   run refuses these too, before starting Ray (`preflight`)
    inputs         every shard listed, the committed ones counted (they are skipped), a sample of the others
                   opened (unreadable: the run quarantines them, exit 1)
    clips          the sampled clips through the job kind's own prepare stage (decode straight to model
                   resolution + its checks) without the flow: a clip that fails there fails in the run with
                   the same reason (exit 3)
    plan           the stage demands against the cluster and the output's writability (`service.runtime.plan`)

`DryRunReport` is the one dry-run report of every job kind (`train --dry-run` fills `facts` and `problems`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


@dataclass
class DryRunReport:
    """What a dry run found. Lines print in order: `facts` (kind-specific), the shard counts and estimate
    (shard jobs), then the unreadable shards, the invalid clips and the `problems` (refusals)."""

    spec_hash: str = ""
    shards: list[str] = field(default_factory=list)
    committed: list[str] = field(default_factory=list)
    unreadable: dict[str, str] = field(default_factory=dict)  # shard -> reason (the run quarantines it)
    sampled_clips: int = 0
    failed_clips: dict[str, str] = field(default_factory=dict)  # "shard#key" -> the run's reason
    frames_sampled: int = 0
    clips_per_shard: float = 0.0
    facts: list[str] = field(default_factory=list)  # kind-specific lines (train: clips with labels, steps)
    problems: list[str] = field(default_factory=list)  # what the run refuses (exit 2)
    shard_job: bool = True  # False: a job with no shard counts to print (train)

    def estimate(self) -> dict:
        todo = len(self.shards) - len(self.committed)
        frames_per_clip = self.frames_sampled / max(1, self.sampled_clips - len(self.failed_clips))
        return {
            "shards_todo": todo,
            "clips_estimate": round(todo * self.clips_per_shard),
            "frames_estimate": round(todo * self.clips_per_shard * frames_per_clip),
        }

    def lines(self) -> list[str]:
        out = list(self.facts)
        if self.shard_job:
            est = self.estimate()
            out += [
                f"spec hash        {self.spec_hash}",
                f"shards           {len(self.shards)} ({len(self.committed)} already committed, "
                f"{est['shards_todo']} to do)",
                f"sampled clips    {self.sampled_clips} ({len(self.failed_clips)} invalid: decoded and checked at "
                "model resolution as the run's prepare stage does)",
                f"estimated work   ~{est['clips_estimate']} clips, ~{est['frames_estimate']} frames",
            ]
        out += [f"UNREADABLE shard {u}: {why}" for u, why in self.unreadable.items()]
        out += [f"INVALID clip     {k}: {why}" for k, why in self.failed_clips.items()]
        out += [f"problem: {p}" for p in self.problems]
        return out


def input_kind(url: str) -> str:
    """"video" | "frames" (a folder of images) | "folder" | "shard" (anything else: read as a tar)."""
    lower = url.lower().split("?")[0]
    if lower.endswith(VIDEO_SUFFIXES):
        return "video"
    if "://" not in url:
        path = Path(url)
        if path.is_dir():
            has_images = any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.rglob("*") if p.is_file())
            return "frames" if has_images else "folder"
        if path.is_file() and lower.endswith(IMAGE_SUFFIXES):
            return "frames"
    return "shard"


def shards_make_command(url: str) -> str:
    """The command that makes clip shards out of a video or a frame folder."""
    src = url.rstrip("/")
    out = str(Path(src).parent / "shards") if "://" not in src else "SHARDS_DIR"
    return f"egomono4d shards make {src} -o {out}"


def input_kind_hint(url: str) -> str:
    """'' for a shard; else '; it is a video/frame folder: run `egomono4d shards make ...` first'."""
    kind = input_kind(url)
    if kind in ("video", "frames"):
        what = "a video" if kind == "video" else "a folder of frames"
        return f"; it is {what}, not a clip shard: run `{shards_make_command(url)}` first"
    if kind == "folder":
        return "; it is a folder: list its shards with a glob (e.g. DIR/*.tar)"
    return ""


def check_inputs_are_shards(spec) -> str | None:
    """The refusal (one line) when `inputs.shards` names videos or frame folders instead of clip shards."""
    for url in spec.inputs.shards:
        kind = input_kind(url)
        if kind in ("video", "frames", "folder"):
            return f"inputs.shards: {url!r}: not a clip shard{input_kind_hint(url)}"
    return None


def check_output_owner(spec) -> str | None:
    """The run's refusal of an output that holds another spec's results (the sink's own check), else None."""
    from egomono4d.commit import SpecChangedError, check_spec_owner
    from service.runtime.kinds import get_kind

    try:
        check_spec_owner(spec.output.url, get_kind(spec).spec_hash(spec), spec.output.on_spec_change)
    except SpecChangedError as exc:
        return str(exc)
    except OSError:  # unreadable / unwritable output: `check_output_writable` names it
        return None
    return None


def output_root(spec, spec_hash: str) -> str:
    """Where the run would write: `output.url`, or `<url>/v-<hash>` when it holds another spec's results and
    `output.on_spec_change: new_version` (the sink's rule, `check_spec_owner`)."""
    from egomono4d.commit import SpecChangedError, check_spec_owner

    url = spec.output.url.rstrip("/")
    try:
        existing = check_spec_owner(url, spec_hash, spec.output.on_spec_change)
    except (SpecChangedError, OSError, ValueError):
        return url
    return f"{url}/v-{spec_hash}" if existing is not None and existing.get("spec_hash") != spec_hash else url


def preflight(spec) -> str | None:
    """What the run refuses before starting Ray (and the dry run too): None, or the one-line reason."""
    return check_inputs_are_shards(spec) or check_output_owner(spec)


def dry_run(spec, *, sample_shards: int = 3, sample_clips: int = 2) -> DryRunReport:
    """Check a shard job's inputs without starting Ray: shards listed, committed ones counted, a sample of
    clips through the kind's prepare stage (decode at model resolution + its checks, no flow)."""
    from egomono4d.io import ClipFailure, ShardFormatError, list_shard, shard_id
    from egomono4d.io.manifests import read_manifest
    from egomono4d.io.shards import list_shards
    from service.runtime.kinds import get_kind, limits_of

    kind = get_kind(spec)
    urls = list_shards(list(spec.inputs.shards))
    report = DryRunReport(spec_hash=kind.spec_hash(spec), shards=urls)
    root = output_root(spec, report.spec_hash)
    for url in urls:
        try:
            if read_manifest(root, shard_id(url)) is not None:
                report.committed.append(url)
        except OSError:  # an unreadable output: reported by check_output_writable
            break
    counts = []
    limits = limits_of(spec)
    for url in [u for u in urls if u not in report.committed][:sample_shards]:
        try:
            refs = list_shard(url, limits)
        except ShardFormatError as exc:
            report.unreadable[url] = f"{exc}{input_kind_hint(url)}"
            continue
        counts.append(len(refs))
        for ref in refs[:sample_clips]:
            report.sampled_clips += 1
            try:
                out = kind.prepare(spec, shard_id(url), url, ref, False)  # the run's decode + checks, no flow
            except Exception as exc:  # the run fails the clip with this reason too
                out = ClipFailure.from_exception(ref.key, exc, stage="decode", shard_id=shard_id(url))
            if isinstance(out, ClipFailure):
                report.failed_clips[f"{url}#{ref.key}"] = out.reason
            else:
                report.frames_sampled += out.num_frames
    report.clips_per_shard = sum(counts) / len(counts) if counts else 0.0
    return report
