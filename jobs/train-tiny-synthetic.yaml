# A small CPU training run of the `tiny` preset on the demo's synthetic clips, after
# `egomono4d pseudolabel jobs/pseudolabel-synthetic.yaml`. 2 Ray Train workers (gloo), random init.
#   egomono4d train jobs/train-tiny-synthetic.yaml
kind: train
name: tiny-synthetic
seed: 0
data:
  shards: [../demo_output/shards/synthetic/synthetic-000000.tar]
  labels: ../demo_output/labels/synthetic
  max_interval: 2
  flow: {name: dis}
  track_grid: 12
model:
  preset: tiny
  init: random
optim:
  lr: 5.0e-4
  batch_size: 1
  steps: 200
scaling:
  num_workers: 2
  cpus_per_worker: 1
checkpoints:
  storage: ../demo_output/runs
  every_steps: 50
  keep_last: 2
