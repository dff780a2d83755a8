# Pseudo-labels for training from the quickstart's synthetic RGB-D shards (docs/quickstart.md, docs/training.md):
#   egomono4d shards synth -o shards --clips 2 --frames 8 --size 96x128
#   egomono4d pseudolabel jobs/quickstart-labels.yaml
# The clips' own depth is the prior (`prior: provided`); paths resolve against this file's folder.
kind: pseudolabel
name: quickstart-labels
inputs:
  shards: ["../shards/*.tar"]
output:
  url: ../out/labels
prior:
  source: provided
flow: {name: dis, dis_preset: fast}
resolution: {height: 96, width: 128, resize: none}
resources: {cpus_per_replica: 0, max_shards_in_flight: 1}
