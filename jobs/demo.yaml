# The bundled demo job (run by `egomono4d demo`, which fills in inputs and output):
# synthetic RGB-D clips with ground truth, reconstructed in `provided` depth mode — poses by
# weighted Procrustes on the clips' own metric depth, 3D flow from DIS flow + 2D tracks.
# No network weights are involved, so what the report shows is real, not a model's guess.
kind: reconstruct
name: demo-synthetic-rgbd
inputs:
  shards: [../demo_output/shards/synthetic/synthetic-000000.tar]
output:
  url: ../demo_output/outputs/synthetic
  on_spec_change: new_version
model:
  name: stand_in          # unused in provided-depth mode (no checkpoint needed)
depth:
  source: provided
intrinsics:
  source: supplied
flow:
  name: dis
  dis_preset: medium
tracks:
  enabled: true
  grid_size: 20
  query_frame: 0
windows:
  size: 4
  overlap: 1
resolution:
  height: 192
  width: 256
  resize: none
products:
  points: false
  tracks3d: true
resources:
  model_replicas: 1
  cpus_per_replica: 0.5
  max_shards_in_flight: 1
  max_clips_in_flight: 2
retries:
  max_attempts: 2
