"""`--dry-run`: list the shards, validate a sample of their clips, estimate the work. Starts nothing."""

from __future__ import annotations

from dataclasses import dataclass, field

from egomono4d.io.output_writer import read_manifest
from egomono4d.io.shard_codec import ShardFormatError, list_shard, load_sample
from jobs.spec import ReconstructJob, spec_hash
from service.shards import list_shards, shard_id
from service.stages import limits_of


@dataclass
class DryRunReport:
    spec_hash: str
    shards: list[str]
    committed: list[str] = field(default_factory=list)
    unreadable: dict[str, str] = field(default_factory=dict)
    sampled_clips: int = 0
    failed_clips: dict[str, str] = field(default_factory=dict)
    frames_sampled: int = 0
    clips_per_shard: float = 0.0

    def estimate(self) -> dict:
        todo = len(self.shards) - len(self.committed)
        frames_per_clip = self.frames_sampled / max(1, self.sampled_clips - len(self.failed_clips))
        return {
            "shards_todo": todo,
            "clips_estimate": round(todo * self.clips_per_shard),
            "frames_estimate": round(todo * self.clips_per_shard * frames_per_clip),
        }

    def lines(self) -> list[str]:
        est = self.estimate()
        out = [
            f"spec hash        {self.spec_hash}",
            f"shards           {len(self.shards)} ({len(self.committed)} already committed, {est['shards_todo']} to do)",
            f"sampled clips    {self.sampled_clips} ({len(self.failed_clips)} invalid)",
            f"estimated work   ~{est['clips_estimate']} clips, ~{est['frames_estimate']} frames",
        ]
        out += [f"UNREADABLE shard {u}: {why}" for u, why in self.unreadable.items()]
        out += [f"INVALID clip     {k}: {why}" for k, why in self.failed_clips.items()]
        return out


def dry_run(spec: ReconstructJob, *, sample_shards: int = 3, sample_clips: int = 2) -> DryRunReport:
    """Check inputs without starting Ray: shard listing, a few clips decoded and validated."""
    urls = list_shards(list(spec.inputs.shards))
    report = DryRunReport(spec_hash=spec_hash(spec), shards=urls)
    root = spec.output.url
    for url in urls:
        if read_manifest(root, shard_id(url)) is not None:
            report.committed.append(url)
    counts = []
    limits = limits_of(spec)
    for url in [u for u in urls if u not in report.committed][:sample_shards]:
        try:
            refs = list_shard(url)
        except ShardFormatError as exc:
            report.unreadable[url] = str(exc)
            continue
        counts.append(len(refs))
        for ref in refs[:sample_clips]:
            report.sampled_clips += 1
            try:
                clip = load_sample(url, ref, limits)
                report.frames_sampled += clip.num_frames
            except Exception as exc:
                report.failed_clips[f"{url}#{ref.key}"] = str(exc)
    report.clips_per_shard = sum(counts) / len(counts) if counts else 0.0
    return report
