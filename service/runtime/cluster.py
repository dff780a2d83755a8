"""Starting (or joining) the Ray cluster of a CLI command (`run`, `train`, `pseudolabel`, `bench train`): one helper."""

from __future__ import annotations

import os
import sys
import time


def init_ray(address: str | None, num_cpus: int | None = None, num_gpus: int | None = None, *,
             dashboard: bool = False, log_to_driver: bool = False, attempts: int = 3) -> bool:
    """`ray.init` unless already connected; returns True when this call started it (the caller shuts it down).

    A local head that fails to come up (on an overloaded machine the raylet can time out waiting for its
    agents) is retried `attempts` times, 5 s apart; joining an existing cluster is tried once."""
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    kwargs = {"address": address, "log_to_driver": log_to_driver}
    if address == "local":
        kwargs.update(num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=dashboard, dashboard_host="127.0.0.1")
    attempts = int(os.environ.get("EGOMONO4D_RAY_INIT_ATTEMPTS", attempts))
    tries = attempts if address == "local" else 1
    for attempt in range(1, tries + 1):
        try:
            ray.init(**kwargs)
            return True
        except Exception as exc:  # the local node did not start: retry, then give up with the reason
            ray.shutdown()
            if attempt == tries:
                raise
            print(f"ray.init failed ({exc}); retrying ({attempt}/{tries})", file=sys.stderr)
            time.sleep(5)
    return False
