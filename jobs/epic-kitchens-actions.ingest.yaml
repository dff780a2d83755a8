# `egomono4d shards make --spec jobs/epic-kitchens-actions.ingest.yaml`: EPIC-KITCHENS-100 as distributed
# (PXX/videos/PXX_YY.MP4 or PXX/rgb_frames/PXX_YY/) → one clip per action segment of the annotation CSVs,
# subsampled to 10 fps with 0.5 s of context, segments over 8 s split into linked parts overlapping by 1 s.
# Then: egomono4d run jobs/epic-kitchens-actions.yaml
kind: ingest
name: epic-kitchens-actions
dataset:
  name: epic-kitchens-100
  root: /data/EPIC-KITCHENS
  annotations:
    - /data/epic-kitchens-100-annotations/EPIC_100_train.csv
    - /data/epic-kitchens-100-annotations/EPIC_100_validation.csv
clips: {context: [0.5, 0.5], target_fps: 10, max_seconds: 8, overlap_seconds: 1, min_frames: 8}
shards: {output: /data/epic-kitchens/action-shards, frame_format: jpg, target_shard_mb: 256}
