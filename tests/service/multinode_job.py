"""Runs one multi-node scenario on a `ray.cluster_utils.Cluster` and prints a JSON result (started as a
subprocess by tests/service/test_multinode.py, so the session's local cluster is not disturbed).

    python -m tests.service.multinode_job SCENARIO SHARDS_GLOB OUT_DIR
scenarios: node_removed (a worker node is removed while its replica has calls in flight; also a clean
run), node_joins (a node with the replica resource joins mid-job: `model_replicas: auto` starts one more),
fake_gpu (one fake GPU, `gpus_per_replica: 1`, `flow.device: cuda`: the job must finish).
"""

from __future__ import annotations

import json
import sys
import threading

import ray
from ray.cluster_utils import Cluster

from jobs.spec import load_spec
from service.runtime import run_job

NODE = {"num_cpus": 1, "object_store_memory": 150 * 1024 * 1024}


def _field(rep, name: str):
    """A replica record's field (a dict in the old single-loop driver, a `Replica` dataclass in the fleet)."""
    return rep[name] if isinstance(rep, dict) else getattr(rep, name)


class Witness:
    """What the job loop did, seen from its `on_event` hook (the loop object rides on every event as
    info["driver"]): which replicas the scheduler marked lost (`Scheduler.replica_lost`), and how many clips
    each replica's actor itself says it processed (`ModelReplica.stats()["clips"]`, asked just before the
    loop retires it). Records only; the runtime decides everything."""

    def __init__(self):
        self.driver = None
        self.lost: list[int] = []
        self.processed: dict[int, dict] = {}

    def _owner_of_replicas(self):
        fleet = getattr(self.driver, "fleet", None)  # the ReplicaFleet, or (older layout) the driver itself
        return fleet if fleet is not None else self.driver

    def attach(self, driver) -> None:
        if self.driver is driver or getattr(driver, "sched", None) is None:
            return
        self.driver = driver
        sched = driver.sched
        lost = sched.replica_lost

        def replica_lost(handle):
            self.lost.append(handle)
            return lost(handle)

        sched.replica_lost = replica_lost
        owner = self._owner_of_replicas()
        name = "retire" if hasattr(owner, "retire") else "_retire"
        retire = getattr(owner, name)

        def retire_and_count(rep, **kw):
            try:
                clips = ray.get(_field(rep, "actor").stats.remote(), timeout=10)["clips"]
            except Exception:
                clips = None  # a dead replica cannot answer
            self.processed[_field(rep, "index")] = {"node": _field(rep, "node"), "clips": clips}
            return retire(rep, **kw)

        setattr(owner, name, retire_and_count)

    def replica_on(self, node_id: str):
        if self.driver is None:
            return None
        return next((r for r in self._owner_of_replicas().replicas if _field(r, "node") == node_id), None)

    def inflight(self, rep) -> int:
        return self.driver.sched.replicas[_field(rep, "index")].inflight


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
            removed: dict = {}
            witness = Witness()

            lock = threading.Lock()

            def try_remove(at: str) -> None:
                with lock:
                    try:
                        rep = witness.replica_on(doomed.node_id)
                        inflight = 0 if removed or rep is None else witness.inflight(rep)
                    except (RuntimeError, KeyError, IndexError, AttributeError):  # the loop is mid-update
                        return
                    if inflight > 0:  # the fault must hit running work, not an idle node
                        removed.update(index=_field(rep, "index"), inflight_calls=inflight, at_event=at)
                        cluster.remove_node(doomed, allow_graceful=False)

            def remove(kind, info):
                witness.attach(info["driver"])
                try_remove(kind)

            # events come only when something finishes; on a quiet machine the doomed replica's calls can all
            # fall between them, so a watcher also polls its in-flight count (the removal needs running work)
            stop = threading.Event()

            def watch():
                while not stop.is_set() and not removed:
                    if witness.driver is not None:
                        try_remove("poll")
                    stop.wait(0.005)

            watcher = threading.Thread(target=watch, daemon=True)
            watcher.start()
            try:
                faulty = run_job(load_spec(provided(pattern, f"{out}/faulty", **res)), on_event=remove)
            finally:
                stop.set()
                watcher.join(timeout=10)
            result = {"clean": clean.to_dict(), "faulty": faulty.to_dict(), "removed": removed,
                      "lost": witness.lost}
        elif scenario == "node_joins":
            cluster.add_node(**NODE, resources={"replica_slot": 1})
            ray.init(address=cluster.address, log_to_driver=False)
            cluster.wait_for_nodes()
            joined: list = []
            witness = Witness()

            def join(kind, info):
                witness.attach(info["driver"])
                if not joined:  # at the first event (a shard listed): the job's work is still ahead
                    joined.append(cluster.add_node(**NODE, resources={"replica_slot": 1}).node_id)

            # 3 s per window (3 per clip, 8 clips: >= 36 s for one replica serving 2 calls at once): enough
            # work left for the replica that starts on the joined node (after the driver's next cluster
            # check and the actor's start) to take some; at 1.5 s on a machine at load ~40 it took none
            spec = stand_in(pattern, f"{out}/joins", 3.0, model_replicas="auto",
                            replica_resources={"replica_slot": 1})
            summary = run_job(load_spec(spec), on_event=join)
            result = {"summary": summary.to_dict(), "joined": joined[0] if joined else None,
                      "processed": list(witness.processed.values())}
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
