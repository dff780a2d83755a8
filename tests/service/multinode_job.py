"""Runs one multi-node scenario on a `ray.cluster_utils.Cluster` and prints a JSON result (started as a
subprocess by tests/service/test_multinode.py, so the session's local cluster is not disturbed).

    python -m tests.service.multinode_job SCENARIO SHARDS_GLOB OUT_DIR
scenarios: node_removed (a worker node holding a replica is removed mid-job; also a clean run),
node_joins (a node with the replica resource joins mid-job: `model_replicas: auto` starts one more),
fake_gpu (one fake GPU, `gpus_per_replica: 1`, `flow.device: cuda`: the job must finish).
"""

from __future__ import annotations

import json
import sys

import ray
from ray.cluster_utils import Cluster

from jobs.spec import load_spec
from service.runtime import run_job

NODE = {"num_cpus": 1, "object_store_memory": 150 * 1024 * 1024}


def provided(pattern: str, out: str, **resources) -> dict:
    return {
        "inputs": {"shards": [pattern]},
        "output": {"url": out},
        "depth": {"source": "provided"},
        "intrinsics": {"source": "supplied"},
        "flow": {"dis_preset": "ultrafast"},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "tracks": {"grid": 6},
        "refine": {"enabled": False},  # runtime behaviour under test, not the refinement (cheaper finish)
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 3, **resources},
        "retries": {"backoff_s": 0.1, "clip_attempts": 4, "max_attempts": 4},
    }


def stand_in(pattern: str, out: str, latency: float, **resources) -> dict:
    return {
        "inputs": {"shards": [pattern]},
        "output": {"url": out},
        "model": {"name": "stand_in", "stand_in_latency_s": latency, "batch_windows": 1},
        "flow": {"name": "none"},
        "tracks": {"enabled": False},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 4, **resources},
        "retries": {"backoff_s": 0.1},
    }


def main(scenario: str, pattern: str, out: str) -> dict:
    cluster = Cluster(initialize_head=True, head_node_args={**NODE, "include_dashboard": False})
    try:
        result: dict = {}
        if scenario == "node_removed":
            cluster.add_node(**NODE, resources={"replica_slot": 1})
            doomed = cluster.add_node(**NODE, resources={"replica_slot": 1})
            ray.init(address=cluster.address, log_to_driver=False)
            cluster.wait_for_nodes()
            res = {"model_replicas": 2, "replica_resources": {"replica_slot": 1}}
            clean = run_job(load_spec(provided(pattern, f"{out}/clean", **res)))
            removed = []

            def remove(kind, info):
                if kind == "clip" and not removed:
                    removed.append(True)
                    cluster.remove_node(doomed, allow_graceful=False)

            faulty = run_job(load_spec(provided(pattern, f"{out}/faulty", **res)), on_event=remove)
            result = {"clean": clean.to_dict(), "faulty": faulty.to_dict(), "removed": bool(removed)}
        elif scenario == "node_joins":
            cluster.add_node(**NODE, resources={"replica_slot": 1})
            ray.init(address=cluster.address, log_to_driver=False)
            cluster.wait_for_nodes()
            joined = []

            def join(kind, info):
                if kind == "clip" and not joined:
                    joined.append(True)
                    cluster.add_node(**NODE, resources={"replica_slot": 1})

            spec = stand_in(pattern, f"{out}/joins", 0.25, model_replicas="auto",
                            replica_resources={"replica_slot": 1})
            summary = run_job(load_spec(spec), on_event=join)
            result = {"summary": summary.to_dict(), "joined": bool(joined)}
        elif scenario == "fake_gpu":
            cluster.add_node(num_cpus=1, num_gpus=1, object_store_memory=150 * 1024 * 1024)
            ray.init(address=cluster.address, log_to_driver=False)
            cluster.wait_for_nodes()
            spec = provided(pattern, f"{out}/gpu", gpus_per_replica=1)
            spec["flow"] = {"name": "dis", "dis_preset": "ultrafast", "device": "cuda"}
            spec["model"] = {"device": "cpu"}
            summary = run_job(load_spec(spec))
            result = {"summary": summary.to_dict()}
        return result
    finally:
        ray.shutdown()
        cluster.shutdown()


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(*sys.argv[1:4]), default=str))
