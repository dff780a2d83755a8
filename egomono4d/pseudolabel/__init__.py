"""egomono4d.pseudolabel: the offline labels of self-supervised training, per clip.

- `priors`: the per-frame depth + normalized intrinsics prior — `unidepth` (UniDepth V2 `.bin` + `.json`)
  or `provided` (the clip's own depth and intrinsics); `degrade_depth` (a monocular-like corruption of
  exact depth, for benchmarks).
- `labels`: `make_labels` → `PseudoLabels` (prior depth float16, normalized K per frame, non-flying
  masks by the reference's `np.gradient` rule, static masks by its epipolar rule, merged with supplied
  `{key}.dynamic.npy` masks).
- `sidecar`: the side-car label shards (`<root>/labels/<shard>.tar`, manifest last) and their readers.
No Ray here; the `kind: pseudolabel` job runs this on the service runtime (`service.runtime.kinds`).
"""

from .labels import PseudoLabels, StaticMaskConfig, make_labels
from .priors import PriorConfig, ProvidedPrior, UniDepthPrior, degrade_depth, get_prior
from .sidecar import LabelShardWriter, LabelStore, read_label_shard, read_labels

__all__ = [
    "LabelShardWriter",
    "LabelStore",
    "PriorConfig",
    "ProvidedPrior",
    "PseudoLabels",
    "StaticMaskConfig",
    "UniDepthPrior",
    "degrade_depth",
    "get_prior",
    "make_labels",
    "read_label_shard",
    "read_labels",
]
