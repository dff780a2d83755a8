# The demo's RGB-only path on the real Epic-Kitchens / HOI4D frames (../shared/data) when no
# checkpoint is given: every clip is fitted to its own DIS flow and flow-chain tracks
# (egomono4d.fitting, EXPERIMENTAL; depth and poses up to scale, focal by FlowMap's search).
# Low resolution and few steps (120 closed-form steps, then the default 100 bundle-adjustment steps) keep it to a
# few CPU minutes per clip on 2 CPUs.
kind: reconstruct
name: demo-real-fit
inputs:
  shards: [../demo_output/shards/real/clips-000000.tar]
output:
  url: ../demo_output/outputs/real-fit
  on_spec_change: new_version
depth:
  source: fit
  fit:
    steps: 120
    init: random
    parametrization: explicit
    points_per_pair: 2048
intrinsics:
  source: predicted
flow:
  name: dis
tracks:
  enabled: true
  grid_size: 16
windows:
  size: 16
  overlap: 4
resolution:
  height: 72
  width: 96
  resize: crop
resources:
  model_replicas: 1
  max_shards_in_flight: 1
# a clip's fit is its only progress event, and on a loaded 2-core machine one clip can take minutes of wall
# time (the 300 s default stopped the demo at load 35 with all 5 clips still fitting)
retries:
  stall_s: 1800
