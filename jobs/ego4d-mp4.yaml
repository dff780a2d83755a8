# Ego4D-style input: one {key}.mp4 per clip (e.g. 2-second clips cut by `egomono4d shards make`
# from the full-scale videos). Frames are resized to cover 288x384 and centre-cropped.
kind: reconstruct
name: ego4d-mp4
inputs:
  shards: ["s3://my-bucket/ego4d/shards/*.tar"]
output:
  url: s3://my-bucket/ego4d/egomono4d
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
limits: {max_frames: 1024, max_side: 3840, max_member_bytes: 1073741824}
