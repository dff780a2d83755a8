# 3D-flow-label extraction from RGB-D clips (e.g. HOI4D / ScanNet-style shards with
# {key}.depth.npy in metres and pixel intrinsics in {key}.json): no network — poses by weighted
# Procrustes on each clip's own metric depth and flow, 3D tracks lifted from 2D flow-chain tracks.
# Outputs are metric (depth_units = metric).
kind: reconstruct
name: rgbd-flow-labels
inputs:
  shards: ["/data/rgbd/shards/*.tar"]
output:
  url: /data/rgbd/flow-labels
model: {name: stand_in}    # unused with depth.source = provided
depth: {source: provided}
intrinsics: {source: supplied}
flow: {name: dis, dis_preset: medium}
tracks: {enabled: true, grid_size: 35, query_frame: 0}
resolution: {height: 288, width: 384, resize: crop}
products: {points: false, tracks3d: true}
resources:
  model_replicas: 2
  cpus_per_replica: 1
  max_shards_in_flight: 4
  max_clips_in_flight: 16
retries: {max_attempts: 3}
