# Evaluation of the demo's synthetic RGB-D job against the ground truth in its shards
# (`egomono4d demo` runs this after the reconstruct job; `egomono4d eval jobs/eval-demo.yaml`
# reruns it by hand). Paths are relative to this file.
kind: evaluate
name: demo-synthetic
datasets:
  - name: synthetic-rgbd
    outputs: ../demo_output/outputs/synthetic
    ground_truth: [../demo_output/shards/synthetic/synthetic-000000.tar]
metrics:
  point_cloud: {f_thresholds_m: [0.01, 0.025, 0.05], max_points: 20000}
  flow3d: {thresholds_m: [0.05, 0.10]}
  camera: {statistic: mean}
  depth: {delta_thresholds: [1.025, 1.05, 1.1, 1.25]}
report:
  url: ../demo_output/report/tables
  formats: [csv, markdown]
