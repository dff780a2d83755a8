"""`service.runtime` imports lazily: the Ray-free scheduler loads neither Ray nor torch (checked in a fresh
interpreter's `sys.modules`), the package exports public names only, and each resolves to its module's object."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.import_graph import ROOT


def _modules_after(statement: str) -> set[str]:
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         check=True).stdout
    return set(json.loads(out.strip().splitlines()[-1]))


def _heavy(modules: set[str]) -> set[str]:
    return {m for m in modules if m.split(".")[0] in ("ray", "torch")}


def test_the_scheduler_imports_without_ray_or_torch():
    loaded = _modules_after("import service.runtime.scheduler, service.runtime.feeder_dispatch, service.runtime.lifecycle")
    assert "service.runtime.scheduler" in loaded  # the probe really imported it
    assert not _heavy(loaded), sorted(_heavy(loaded))[:10]


def test_importing_the_package_loads_none_of_its_modules():
    loaded = _modules_after("import service.runtime")
    assert not _heavy(loaded), sorted(_heavy(loaded))[:10]
    assert not {m for m in loaded if m.startswith("service.runtime.")}


def test_the_package_exports_public_names_that_resolve():
    import service.runtime as runtime
    from service.runtime import driver, errors, pool

    assert runtime.__all__ and all(not name.startswith("_") for name in runtime.__all__)
    assert runtime.run_job is driver.run_job and runtime.JobError is errors.JobError
    assert runtime.WarmPool is pool.WarmPool
    for name in runtime.__all__:
        assert getattr(runtime, name) is not None
    try:
        runtime._ForwardOrder  # noqa: B018
    except AttributeError as exc:
        assert "_ForwardOrder" in str(exc)
    else:
        raise AssertionError("service.runtime exports a private name")


def test_the_drivers_successor_classes_stay_readable():
    """Issue 18: `Driver` (611 lines, 42 attributes) was split into an executor, a replica fleet, a reporter and
    the feeders' classes; each stays under 300 lines (counted by `ast`, docstrings included)."""
    import ast

    sizes = {}
    for name in ("driver", "executor", "fleet", "reporter", "feeder"):
        tree = ast.parse((ROOT / "service" / "runtime" / f"{name}.py").read_text())
        sizes.update({f"{name}.{c.name}": c.end_lineno - c.lineno + 1 for c in tree.body if isinstance(c, ast.ClassDef)})
    assert {"driver.Driver", "executor.Executor", "fleet.ReplicaFleet", "reporter.Reporter", "feeder.FeederSet"} <= set(sizes)
    assert {k: n for k, n in sizes.items() if n > 300} == {}
