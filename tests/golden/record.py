"""Record the golden fixture (tests/golden/fixtures/) from the code on PYTHONPATH.

Recorded once from the base commit of issue 18 (8ad2807):

    git worktree add /tmp/base 8ad2807 && cp -r tests/golden /tmp/base/tests/
    cd /tmp/base && PYTHONPATH=/tmp/base python tests/golden/record.py --out <repo>/tests/golden/fixtures

Rerun it only for a change of outputs that is meant (and say so in the commit): the test compares against
these files. Writes reconstruct/<table>.parquet, labels.npz, train.json.

train.json was re-recorded alone at a154234 (the base's is kept as train-8ad2807.json; test_golden's
RERECORDED_TRAIN says why): run the three jobs as `main` does and write only `train_steps(work)`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the checkout this file is in


def main() -> None:
    import numpy as np
    import pyarrow.parquet as pq
    import ray

    from tests.golden.golden_jobs import pseudolabel_job, reconstruct_job, train_steps

    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=str(Path(__file__).parent / "fixtures"))
    out = Path(parser.parse_args().out)
    (out / "reconstruct").mkdir(parents=True, exist_ok=True)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             object_store_memory=1_500_000_000)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        for name, table in reconstruct_job(work).items():
            pq.write_table(table, out / "reconstruct" / f"{name}.parquet", compression="zstd")
        t1 = time.perf_counter()
        np.savez_compressed(out / "labels.npz", **pseudolabel_job(work))
        t2 = time.perf_counter()
        (out / "train.json").write_text(json.dumps(train_steps(work), indent=1, sort_keys=True) + "\n")
        print(f"reconstruct {t1 - t0:.1f} s, pseudolabel {t2 - t1:.1f} s, train {time.perf_counter() - t2:.1f} s")
    ray.shutdown()
    print("recorded", sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()))


if __name__ == "__main__":
    main()
