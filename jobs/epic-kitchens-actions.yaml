# EPIC-KITCHENS-100 action segments → language-tagged 3D flow labels (docs/datasets.md).
# Shards first, one clip per action segment of EPIC_100_train.csv (the spec form of the same command:
# jobs/epic-kitchens-actions.ingest.yaml):
#   egomono4d shards make /data/EPIC-KITCHENS --dataset epic-kitchens-100 \
#     --annotations /data/epic-kitchens-100-annotations/EPIC_100_train.csv \
#     --target-fps 10 --context 0.5 0.5 --max-seconds 8 --overlap-seconds 1 --min-clip-frames 8 \
#     -o /data/epic-kitchens/action-shards
# Each clip's narration_id, video, participant, segment frames/times, narration, verb/noun (+ classes)
# ride in its {key}.json and land in the `clips` table as typed columns.
kind: reconstruct
name: epic-kitchens-actions
inputs:
  shards: ["/data/epic-kitchens/action-shards/clips-*.tar"]
output:
  url: /data/epic-kitchens/egomono4d-actions
model:
  name: egomono4d
  preset: vitl14
  checkpoint: /models/egomono4d/egomono4d.ckpt
  device: auto
  dtype: float16
  batch_windows: 16
depth: {source: model}
intrinsics: {source: predicted}
flow:
  name: gmflow
  weights: /models/gmflow/gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth
  device: cuda
tracks: {enabled: true, grid_size: 35}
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
