"""`egomono4d bench …`: the benchmarks, one module per command (they print figures and assert nothing).

The library (`egomono4d/`) stays the method; what measures it lives here:
- `correspondence`: flow/track/mask accuracy and speed
- `consistency`: long clips, drift before/after refinement, track coverage
- `fit`: per-clip fitting vs ground truth
- `metrics`: time of the paper's metrics
- `model`: forward_window speed and memory
- `pipeline`: pipeline efficiency, scaling, memory, bytes per frame
- `control_plane`: driver CPU and Ray calls per clip, clips/s one driver feeds
- `train`: training on synthetic shards, accuracy before/after against baselines
"""
