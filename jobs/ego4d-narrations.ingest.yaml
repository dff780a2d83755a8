# `egomono4d shards make --spec jobs/ego4d-narrations.ingest.yaml`: Ego4D (ego4d.json, v2/full_scale/*.mp4,
# v2/annotations/narration.json) → a 2 s clip around each narration of pass 1, at 10 fps.
# Then: egomono4d run jobs/ego4d-narrations.yaml
kind: ingest
name: ego4d-narrations
dataset: {name: ego4d, root: /data/ego4d, source: narrations, passes: [narration_pass_1], window: [1.0, 1.0]}
clips: {target_fps: 10, min_frames: 8}
shards: {output: /data/ego4d/narration-shards, frame_format: jpg}
