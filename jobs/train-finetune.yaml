# Fine-tune the released EgoMono4D (ViT-L/14) on your pseudo-labelled footage: 8 GPU workers, bf16 autocast,
# the reference's optimisation (Adam 5e-5, clip 10, 2 samples per GPU, encoder frozen).
#   egomono4d train jobs/train-finetune.yaml --dry-run      # counts clips, samples, steps
#   egomono4d train jobs/train-finetune.yaml --address auto # on a Ray cluster; rerun the same command to resume
kind: train
name: finetune-vitl14
seed: 0
data:
  shards: [../my_shards/train-*.tar]
  labels: ../my_labels/train
  val_shards: [../my_shards/val-*.tar]
  val_labels: ../my_labels/val
  frames: 4
  max_interval: 4
  augment: true
  flow: {name: gmflow, weights: ../weights/gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth, device: cuda}
  track_grid: 35
model:
  preset: vitl14
  init: released
  weights: ../weights/egomono4d/last.ckpt
  autocast: bf16
optim:
  lr: 5.0e-5
  grad_clip: 10
  batch_size: 2
  steps: 20000
  max_nonfinite_in_row: 5
scaling:
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 6
checkpoints:
  storage: s3://my-bucket/egomono4d-runs
  every_steps: 1000
  keep_last: 3
validation:
  every_steps: 1000
  max_clips: 64
faults:
  max_failures: 5
