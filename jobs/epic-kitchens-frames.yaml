# Epic-Kitchens-style input: clip shards of ordered JPEG frames ({key}.0000.jpg ...), as written by
# `egomono4d shards make rgb_frames/P01/ ...` with the reference preprocessing (288x384 crops).
# Depth, intrinsics and poses from EgoMono4D (ViT-L/14); depth is up to one scale per clip.
kind: reconstruct
name: epic-kitchens-frames
inputs:
  shards: ["/data/epic-kitchens/shards/clips-{000000..000999}.tar"]
output:
  url: /data/epic-kitchens/egomono4d
model:
  name: egomono4d
  preset: vitl14
  checkpoint: /models/egomono4d/egomono4d.ckpt
  device: auto
  dtype: float16
  batch_windows: 16
depth:
  source: model
intrinsics:
  source: predicted
flow:
  name: gmflow
  weights: /models/gmflow/gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth
  device: cuda
tracks:
  enabled: true
  grid_size: 35
windows: {size: 4, overlap: 1}
resolution: {height: 288, width: 384, resize: crop}
products: {points: false, tracks3d: true}
resources:
  model_replicas: 8
  gpus_per_replica: 1
  cpus_per_replica: 2
  cpus_per_decode: 1
  cpus_per_correspond: 1
  cpus_per_finish: 1
  max_shards_in_flight: 16
  max_clips_in_flight: 64
  recycle_replica_after_clips: 2000
retries: {max_attempts: 3}
limits: {max_frames: 2048, max_side: 1920}
