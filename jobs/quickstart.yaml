# The quickstart's first job (docs/quickstart.md "A first session"): the synthetic RGB-D shards of
#   egomono4d shards synth -o shards --clips 2 --frames 8 --size 96x128
# reconstructed from their own metric depth (no weights): DIS flow -> poses, 3D flow labels.
# Paths resolve against this file's folder: ../shards is the `shards/` next to `jobs/`.
#   egomono4d run jobs/quickstart.yaml
kind: reconstruct
name: quickstart
inputs:
  shards: ["../shards/*.tar"]
output:
  url: ../out/quickstart
model: {name: stand_in}    # unused with depth.source = provided
depth: {source: provided}
intrinsics: {source: supplied}
flow: {name: dis, dis_preset: fast}
tracks: {enabled: true, grid_size: 12, query_frame: 0}
windows: {size: 4, overlap: 1}
resolution: {height: 96, width: 128, resize: none}
products: {points: false, tracks3d: true}
resources: {model_replicas: 1, cpus_per_replica: 0}
