"""Training on Ray: the `kind: pseudolabel` job (per-shard label tasks) and the `kind: train` job (Ray Train)."""
