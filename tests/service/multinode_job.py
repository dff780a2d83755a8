"""Runs the multi-node scenarios on ONE `ray.cluster_utils.Cluster` and prints a JSON result (started as a
subprocess by tests/service/test_multinode.py, so the session's local cluster is not disturbed).

    python -m tests.service.multinode_job OUT_DIR SHARDS_4x2_GLOB SHARDS_1x2_GLOB

The scenarios run in this order on one cluster (one head start, one Ray import; each scenario adds the
nodes it needs), each scenario's result (or its traceback) under its name in the one RESULT line:
  node_joins   head + node A (`replica_slot`); a node B with the replica resource joins mid-job:
               `model_replicas: auto` starts one more, and the replica on B processes clips.
  fake_gpu     + node C with one fake GPU, `gpus_per_replica: 1`, `flow.device: cuda`: the job must finish.
  node_removed A and B serve 2 replicas; B is removed while its replica has calls in flight: the lost
               work is retried and the replica counted lost. Its clean reference is node_joins' run (same
               shards and settings but the stand-in's latency, which changes no output; a clean run of
               its own only when node_joins failed).
What is asserted on the replicas comes from the job's own `JobSummary` (`replicas_lost`, `replicas`: per
replica node, clips sent / processed, lost); only the fault trigger looks at the running loop (which replica
is on the doomed node and how many calls it has in flight).
"""

from __future__ import annotations

import json
import sys
import threading
import time
import traceback

import ray
from ray.cluster_utils import Cluster

from jobs.spec import load_spec
from service.runtime import run_job

NODE = {"num_cpus": 1, "object_store_memory": 150 * 1024 * 1024}


class Trigger:
    """The fault trigger's view of the running loop (the loop object rides on every event as info["driver"]):
    which replica runs on a node, and how many calls the scheduler has in flight on it. Reads only."""

    def __init__(self):
        self.driver = None

    def attach(self, driver) -> None:
        if getattr(driver, "sched", None) is not None:
            self.driver = driver

    def replica_on(self, node_id: str):
        if self.driver is None:
            return None
        return next((r for r in self.driver.fleet.replicas if r.node == node_id), None)

    def inflight(self, rep) -> int:
        return self.driver.sched.replicas[rep.index].inflight


def provided(pattern: str, out: str, **resources) -> dict:
    return {
        "inputs": {"shards": [pattern]},
        "output": {"url": out},
        "depth": {"source": "provided"},
        "intrinsics": {"source": "supplied"},
        "flow": {"dis_preset": "ultrafast"},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "tracks": {"grid_size": 6},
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


def node_joins(cluster: Cluster, pattern: str, out: str) -> tuple[dict, object]:
    joined: list = []

    def join(kind, info):
        if not joined:  # at the first event (a shard listed): the job's work is still ahead
            joined.append(cluster.add_node(**NODE, resources={"replica_slot": 1}))

    # 3 s per window (3 per clip, 8 clips: >= 36 s for one replica serving 2 calls at once): enough
    # work left for the replica that starts on the joined node (after the driver's next cluster
    # check and the actor's start) to take some; at 1.5 s on a machine at load ~40 it took none.
    # The removal scenario's settings otherwise (DIS flow, tracks): this run is also its clean reference.
    spec = removal_spec(pattern, f"{out}/joins", latency=3.0, model_replicas="auto",
                        replica_resources={"replica_slot": 1})
    summary = run_job(load_spec(spec), on_event=join)
    node = joined[0] if joined else None
    return {"summary": summary.to_dict(), "joined": node.node_id if node else None}, node


def _gpu_nodes() -> int:
    return sum(1 for n in ray.nodes() if n["Alive"] and n["Resources"].get("GPU", 0) > 0)


def fake_gpu(cluster: Cluster, pattern: str, out: str) -> dict:
    for attempt in range(3):  # an overloaded machine can miss the node's start deadline: retry
        try:
            cluster.add_node(num_cpus=1, num_gpus=1, object_store_memory=150 * 1024 * 1024)
            break
        except Exception:
            for _ in range(60):  # the timed-out node may still register: then it is the one GPU node
                if _gpu_nodes():
                    break
                time.sleep(1)
            if _gpu_nodes() or attempt == 2:
                break
    cluster.wait_for_nodes()
    assert _gpu_nodes() == 1, f"the scenario needs exactly one GPU node, the cluster has {_gpu_nodes()}"
    spec = provided(pattern, f"{out}/gpu", gpus_per_replica=1)
    spec["flow"] = {"name": "dis", "dis_preset": "ultrafast", "device": "cuda"}
    spec["model"] = {"device": "cpu"}
    return {"summary": run_job(load_spec(spec)).to_dict()}


def removal_spec(pattern: str, out: str, latency: float = 0.5, **resources) -> dict:
    """The stand-in at 0.5 s per window with DIS flow and tracks on: every call stays in flight long enough
    for the fault to hit it, and the clean and faulty outputs (planes, lifted tracks) are deterministic
    (the latency does not change them). (With provided depth a call lasts milliseconds: on a quiet machine
    the first replica finished all 8 clips before the doomed node's replica was sent one, and the fault
    never hit.)"""
    spec = stand_in(pattern, out, latency, **resources)
    spec.update(flow={"dis_preset": "ultrafast"}, tracks={"grid_size": 6}, refine={"enabled": False},
                retries={"backoff_s": 0.1, "clip_attempts": 4, "max_attempts": 4})
    spec["resources"]["max_clips_in_flight"] = 3
    return spec


def node_removed(cluster: Cluster, doomed, pattern: str, out: str, clean: dict | None = None) -> dict:
    """`doomed` (a `replica_slot` node) is removed while its replica has calls in flight. `clean`: the
    summary of a fault-free run of the same shards and settings whose output is `{out}/joins` (the join
    scenario's); without one, a clean run first (to `{out}/clean`)."""
    res = {"model_replicas": 2, "replica_resources": {"replica_slot": 1}}
    clean_dir = "joins"
    if clean is None:
        clean_dir = "clean"
        clean = run_job(load_spec(removal_spec(pattern, f"{out}/clean", **res))).to_dict()
    removed: dict = {}
    trigger = Trigger()
    lock = threading.Lock()

    def try_remove(at: str) -> None:
        with lock:
            try:
                rep = trigger.replica_on(doomed.node_id)
                inflight = 0 if removed or rep is None else trigger.inflight(rep)
            except (RuntimeError, KeyError, IndexError, AttributeError):  # the loop is mid-update
                return
            if inflight > 0:  # the fault must hit running work, not an idle node
                removed.update(index=rep.index, inflight_calls=inflight, at_event=at)
                cluster.remove_node(doomed, allow_graceful=False)

    def remove(kind, info):
        trigger.attach(info["driver"])
        try_remove(kind)

    # events come only when something finishes; on a quiet machine the doomed replica's calls can all
    # fall between them, so a watcher also polls its in-flight count (the removal needs running work)
    stop = threading.Event()

    def watch():
        while not stop.is_set() and not removed:
            if trigger.driver is not None:
                try_remove("poll")
            stop.wait(0.005)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        faulty = run_job(load_spec(removal_spec(pattern, f"{out}/faulty", **res)), on_event=remove)
    finally:
        stop.set()
        watcher.join(timeout=10)
    return {"clean": clean, "clean_dir": clean_dir, "faulty": faulty.to_dict(), "removed": removed,
            "doomed": doomed.node_id}


def _guarded(result: dict, name: str, fn, *args):
    try:
        value = fn(*args)
    except Exception:
        result[name] = {"error": traceback.format_exc()}
        return None
    if isinstance(value, tuple):
        result[name], extra = value
        return extra
    result[name] = value
    return None


def start_cluster(tries: int = 3) -> Cluster:
    """The head node; a start that times out (an overloaded machine: the GCS misses Ray's node-info
    deadline) is retried from scratch."""
    for attempt in range(tries):
        cluster = Cluster()
        try:
            cluster.add_node(**NODE, include_dashboard=False)
            return cluster
        except Exception:
            cluster.shutdown()
            if attempt == tries - 1:
                raise
            time.sleep(5)
    raise AssertionError("unreachable")


def main(out: str, pattern_4x2: str, pattern_1x2: str) -> dict:
    cluster = start_cluster()
    try:
        cluster.add_node(**NODE, resources={"replica_slot": 1})
        ray.init(address=cluster.address, log_to_driver=False)
        cluster.wait_for_nodes()
        result: dict = {}
        joined = _guarded(result, "node_joins", node_joins, cluster, pattern_4x2, out)
        _guarded(result, "fake_gpu", fake_gpu, cluster, pattern_1x2, out)
        clean = None if "error" in result["node_joins"] else result["node_joins"]["summary"]
        if joined is None:  # the join failed: a second replica node for the removal scenario
            joined = cluster.add_node(**NODE, resources={"replica_slot": 1})
            cluster.wait_for_nodes()
        _guarded(result, "node_removed", node_removed, cluster, joined, pattern_4x2, out, clean)
        return result
    finally:
        ray.shutdown()
        cluster.shutdown()


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(*sys.argv[1:4]), default=str))
