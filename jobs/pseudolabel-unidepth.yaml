# Pseudo-labels for your own footage (clip shards from `egomono4d shards make`): UniDepth V2 ViT-L depth +
# intrinsics per frame (the reference's prior), epipolar static masks; hand-object masks supplied as
# {key}.dynamic.npy win on the frames where they mark pixels (the reference's Epic-Kitchens rule).
#   egomono4d pseudolabel jobs/pseudolabel-unidepth.yaml --set inputs.shards='[s3://bucket/clips/train-{000000..000099}.tar]'
kind: pseudolabel
name: pseudolabel-unidepth
inputs:
  shards: [../my_shards/train-*.tar]
output:
  url: ../my_labels/train
prior:
  source: unidepth
  weights: ../weights/unidepth-v2-vitl14.bin     # + unidepth-v2-vitl14.json beside it
  device: auto
  batch_frames: 8
static:
  method: epipolar
  supplied: prefer
flow:
  name: dis
resolution:
  height: 288
  width: 384
  resize: crop
resources:
  cpus_per_decode: 2
  model_replicas: 1          # UniDepth replicas (prior.batch_frames frames of several clips per forward)
  gpus_per_replica: 1        # each replica holds one GPU (the prior on CUDA)
  max_shards_in_flight: 4
retries:
  max_attempts: 3
