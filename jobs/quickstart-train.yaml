# A tiny training run on the quickstart's shards and pseudo-labels (docs/training.md):
#   egomono4d pseudolabel jobs/quickstart-labels.yaml
#   egomono4d train jobs/quickstart-train.yaml --dry-run      # counts samples and steps, starts nothing
#   egomono4d train jobs/quickstart-train.yaml                # a per-step bar with the loss
kind: train
name: quickstart-train
seed: 0
data:
  shards: ["../shards/*.tar"]
  labels: ../out/labels
  max_interval: 2
  flow: {name: dis}
  track_grid: 12
model: {preset: tiny, init: random}
optim: {lr: 5.0e-4, batch_size: 1, steps: 20}
scaling: {num_workers: 1, cpus_per_worker: 1}
checkpoints: {storage: ../out/runs, every_steps: 10, keep_last: 1}
