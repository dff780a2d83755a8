"""TEMPORARY stand-in for helper C's training data (egomono4d.training.data), deleted when it lands.

Same contract: `TrainingData(cfg, shards, labels_url).batch(seed, epoch, rank, world_size, step, batch_size)
-> (batch dict, skipped [(key, reason)])`; per sample two sub-clips of one clip (random frame interval in
[1, max_interval]); online DIS flow with the reference's photometric masks; flow-chain tracks from frame 0.
No augmentation. Sampling is a pure function of (seed, step, rank).
"""

from __future__ import annotations

import numpy as np
import torch


class TrainingData:
    def __init__(self, cfg, shards: list[str], labels_url: str):
        from egomono4d.io.shard_codec import list_shard
        from egomono4d.pseudolabel import LabelStore
        from service.shards import list_shards

        self.cfg = cfg
        self.labels = LabelStore(labels_url)
        self.items = []
        self.skipped_at_start = []
        for url in list_shards(list(shards)):
            for ref in list_shard(url):
                if ref.key in self.labels:
                    self.items.append((url, ref))
                else:
                    self.skipped_at_start.append((ref.key, self.labels.failed.get(ref.key, "no pseudo-labels")))
        if not self.items:
            raise ValueError(f"no clip of {shards} has pseudo-labels under {labels_url}")
        self._clips: dict = {}
        self._flow = None
        self._tracker = None

    @property
    def num_clips(self) -> int:
        return len(self.items)

    def _clip(self, index: int):
        from egomono4d.io import ClipLimits
        from egomono4d.io.preprocess import Preprocessing
        from egomono4d.io.shard_codec import load_sample

        if index not in self._clips:
            url, ref = self.items[index]
            clip = load_sample(url, ref, ClipLimits(**self.cfg.limits.model_dump()))
            lab = self.labels.get(ref.key)
            info = lab.info
            pre = Preprocessing.to_resolution((clip.height, clip.width), (info["height"], info["width"]), info["resize"])
            frames = np.stack([pre.image(f) for f in clip.frames])
            if len(self._clips) > 64:
                self._clips.pop(next(iter(self._clips)))
            self._clips[index] = (frames, lab)
        return self._clips[index]

    def _providers(self):
        from egomono4d.correspondence.flow import FlowConfig, get_flow_provider
        from egomono4d.correspondence.tracks import TrackConfig, get_track_provider

        if self._flow is None:
            f = self.cfg.flow
            self._flow = get_flow_provider(FlowConfig(name=f.name, dis_preset=f.dis_preset, weights=f.weights,
                                                      device=f.device, num_threads=1))
            self._tracker = get_track_provider(TrackConfig(name="flow_chain", grid_size=self.cfg.track_grid,
                                                           query_frame=0))
        return self._flow, self._tracker

    def _subclip(self, frames, lab, idx):
        from egomono4d.geometry import unproject

        flow_p, tracker = self._providers()
        sub = frames[idx]
        _t, h, w = sub.shape[:3]
        flows = flow_p.compute(sub)
        tracks = tracker.track(sub, flows=flows)
        scale = np.array([w, h], np.float32)
        depth = torch.from_numpy(lab.prior_depth[idx].astype(np.float32))
        K = torch.from_numpy(lab.prior_intrinsics[idx].astype(np.float32))
        return {
            "videos": torch.from_numpy(sub).permute(0, 3, 1, 2).float() / 255,
            "flows_forward": torch.from_numpy(flows.forward / scale),
            "flows_backward": torch.from_numpy(flows.backward / scale),
            "flows_forward_mask": torch.from_numpy(flows.forward_photometric),
            "flows_backward_mask": torch.from_numpy(flows.backward_photometric),
            "prior_points": unproject(depth, K, normalized=True),
            "non_flying": torch.from_numpy(lab.non_flying[idx].astype(np.float32)),
            "static_masks": torch.from_numpy(lab.static[idx].astype(np.float32)),
            "track_xy": torch.from_numpy(tracks.positions / scale),
            "track_visibility": torch.from_numpy(tracks.visible),
        }

    def batch(self, seed: int, epoch: int, rank: int, world_size: int, step: int, batch_size: int):
        rng = np.random.default_rng([seed, step, rank])
        rows, skipped = [], []
        for i in range(batch_size):
            sample = (step * world_size + rank) * batch_size + i
            order = np.random.default_rng([seed, sample // self.num_clips]).permutation(self.num_clips)
            index = int(order[sample % self.num_clips])
            frames, lab = self._clip(index)
            T = frames.shape[0]
            n = self.cfg.frames
            for _ in range(2):
                k = int(rng.integers(1, self.cfg.max_interval + 1))
                k = max(1, min(k, (T - 1) // (n - 1)))
                start = int(rng.integers(0, T - (n - 1) * k))
                rows.append(self._subclip(frames, lab, np.arange(start, start + n * k, k)[:n]))
        batch = {key: torch.stack([r[key] for r in rows]) for key in rows[0]}
        return batch, skipped
