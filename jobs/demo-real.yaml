# The demo's model path on real Epic-Kitchens / HOI4D frames (../shared/data): EgoMono4D
# (ViT-L/14) predicts depth up to scale, intrinsics and poses. Runs only with weights:
# `egomono4d demo` sets model.checkpoint from EGOMONO4D_CHECKPOINT (or --checkpoint).
kind: reconstruct
name: demo-real-frames
inputs:
  shards: [../demo_output/shards/real/clips-000000.tar]
output:
  url: ../demo_output/outputs/real
  on_spec_change: new_version
model:
  name: egomono4d
  preset: vitl14
  checkpoint: null        # filled in by the demo; without one the demo says so and skips this job
  device: auto
depth:
  source: model
intrinsics:
  source: predicted
flow:
  name: dis
tracks:
  enabled: true
  grid_size: 20
resolution:
  height: 288
  width: 384
  resize: crop
resources:
  model_replicas: 1
  max_shards_in_flight: 1
