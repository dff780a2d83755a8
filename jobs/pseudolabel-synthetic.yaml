# Pseudo-labels for the demo's synthetic RGB-D clips (`make demo` writes the shard): the `provided` prior
# (each clip's own depth.npy + intrinsics), epipolar static masks on DIS flow. Paths relative to this file.
#   egomono4d pseudolabel jobs/pseudolabel-synthetic.yaml
kind: pseudolabel
name: pseudolabel-synthetic
inputs:
  shards: [../demo_output/shards/synthetic/synthetic-000000.tar]
output:
  url: ../demo_output/labels/synthetic
prior:
  source: provided
static:
  method: epipolar
  quantile: 0.8
  binary_open_value: 5000
  supplied: prefer          # a clip's {key}.dynamic.npy wins on frames where it marks pixels
  flying_threshold: 0.05
flow:
  name: dis
  dis_preset: medium
resolution:
  height: 192
  width: 256
  resize: none
resources:
  cpus_per_decode: 1
  cpus_per_replica: 0       # the provided prior needs no CPU of its own on the replica
  max_shards_in_flight: 2
retries:
  max_attempts: 2
