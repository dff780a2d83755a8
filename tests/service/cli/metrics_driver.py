"""A driver for the metrics-export test: attach to a head, run one job (its first shard attempt fails
once: a committer is killed, so the retry counter moves), print the summary, then stay alive until
stdin closes so the driver's metrics stay exported while the test scrapes them.

    python -m tests.service.cli.metrics_driver SPEC GCS_ADDRESS
"""

from __future__ import annotations

import json
import sys


def main(spec_path: str, address: str) -> int:
    import ray

    from jobs.spec import load_spec
    from service.runtime import run_job

    ray.init(address=address, log_to_driver=False, configure_logging=False)
    killed: list[str] = []

    def committer(run):
        return getattr(run, "data", {}).get("committer") or getattr(run, "committer", None)

    def kill_one_committer(kind: str, info: dict) -> None:  # the runtime's on_event hook (as tests/service/test_faults)
        if kind == "clip" and not killed:
            runs = [r for r in info["driver"].active_runs if committer(r) is not None]
            if runs:
                ray.kill(committer(runs[0]), no_restart=True)
                killed.append(str(getattr(runs[0], "id", runs[0])))

    summary = run_job(load_spec(spec_path), on_event=kill_one_committer)
    print(json.dumps({"committed": summary.shards_committed, "quarantined": summary.shards_quarantined,
                      "retries": summary.shard_retries, "clips_ok": summary.clips_ok, "killed": killed}),
          flush=True)  # fmt: skip
    sys.stdin.read()
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
