# Ego4D narrations → language-tagged 3D flow labels (docs/datasets.md). Shards first: a 2 s window
# (1 s before, 1 s after) around each narration of pass 1 (jobs/ego4d-narrations.ingest.yaml):
#   egomono4d shards make /data/ego4d --dataset ego4d --narrations --window 1 1 --target-fps 10 \
#     -o /data/ego4d/narration-shards
# (`--fho` instead: one clip per hand-object interaction of fho_main.json, with its pre/pnr/post frames.)
kind: reconstruct
name: ego4d-narrations
inputs:
  shards: ["/data/ego4d/narration-shards/clips-*.tar"]
output:
  url: /data/ego4d/egomono4d-narrations
model:
  name: egomono4d
  preset: vitl14
  checkpoint: /models/egomono4d/egomono4d.ckpt
  device: auto
  dtype: bfloat16
  batch_windows: 16
depth: {source: model}
intrinsics: {source: predicted}
flow: {name: dis, dis_preset: medium}
tracks: {enabled: true, grid_size: 35}
resolution: {height: 288, width: 384, resize: crop}
resources:
  model_replicas: 4
  gpus_per_replica: 1
  cpus_per_replica: 1
  cpus_per_decode: 1
  cpus_per_correspond: 1
  max_shards_in_flight: 8
  max_clips_in_flight: 48
retries: {max_attempts: 3}
limits: {max_frames: 1024, max_side: 3840}
