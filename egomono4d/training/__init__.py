"""egomono4d.training: the trainer-side pieces of self-supervised training, importable without Ray.

- `optim`: which parameters train (DINOv2 encoder and the unused camera-token transformers frozen),
  Adam, gradient clipping; where training starts (`init_model`).
- `step`: one optimisation step with the non-finite guard.
- `checkpoint`: the training checkpoint folder (safetensors weights + JSON config + optimizer/step/RNG).
- `metrics`: the declared metric names and the Ray / TensorBoard sink.
The data side (sub-clip sampling, augmentation, online flow, tracks) lives beside these modules.
- `data` (C): `TrainDataConfig`, `TrainingData(cfg, shards, labels_url).batch(seed, epoch, rank, world_size, step,
  batch_size)`, `Prefetcher` (read-ahead + data-wait times); `sampling`, `augment`: see their docstrings.
"""
