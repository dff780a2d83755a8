# The paper's tables for the quickstart's output against the synthetic shards' exact ground truth:
#   egomono4d eval jobs/quickstart-eval.yaml      -> out/eval/{pointcloud,flow3d,camera,depth}.{csv,md}
kind: evaluate
name: quickstart
datasets:
  - name: synthetic-rgbd
    outputs: ../out/quickstart
    ground_truth: ["../shards/*.tar"]
report:
  url: ../out/eval
  formats: [csv, markdown]
