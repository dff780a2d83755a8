# `egomono4d shards make --spec jobs/hoi4d-rgbd.ingest.yaml`: HOI4D (ZY*/H*/C*/N*/S*/s*/T*/align_rgb +
# align_depth, camera_params/<camera>/intrin.npy) → one RGB-D clip per sequence, depth in metres.
# Then: egomono4d run jobs/hoi4d-rgbd.yaml
kind: ingest
name: hoi4d-rgbd
dataset: {name: hoi4d, root: /data/HOI4D_release}
shards: {output: /data/hoi4d/shards, frame_format: png}
