# HOI4D RGB-D sequences → metric 3D flow labels with no network (docs/datasets.md): the sensor's aligned
# depth (align_depth/*.png, millimetres) and intrinsics (camera_params/<camera>/intrin.npy) are provided.
# Shards first (jobs/hoi4d-rgbd.ingest.yaml):
#   egomono4d shards make /data/HOI4D_release --dataset hoi4d -o /data/hoi4d/shards
kind: reconstruct
name: hoi4d-rgbd
inputs:
  shards: ["/data/hoi4d/shards/clips-*.tar"]
output:
  url: /data/hoi4d/flow-labels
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
