"""The bundled demo (`egomono4d demo`, `make demo`): sample shards, a reconstruct job on local Ray,
evaluation against ground truth, and a markdown + PNG report."""

from service.demo.run import DemoOptions, DemoResult, run_demo
from service.demo.samples import SyntheticSamples, shared_data_dir

__all__ = ["DemoOptions", "DemoResult", "SyntheticSamples", "run_demo", "shared_data_dir"]
