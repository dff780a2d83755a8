"""The skip guard of tests/conftest.py: a skip for a reason not on the allow-list fails the run.

Each case runs a separate pytest process (the guard is a session hook), on small test files written
here or on a real suite file with a required optional package hidden."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _pytest(args: list[str], cwd: Path, env_extra: dict[str, str] | None = None, pythonpath: list[str] = ()):
    env = {k: v for k, v in os.environ.items() if k not in ("EGOMONO4D_ALLOW_SKIPS", "PYTEST_ADDOPTS")}
    env["PYTHONPATH"] = os.pathsep.join([*pythonpath, str(REPO_ROOT)])
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )


def _inner_suite(tmp_path: Path, body: str) -> Path:
    """A folder whose conftest is the project's (its hooks), with one test file `test_inner.py`."""
    (tmp_path / "conftest.py").write_text("from tests.conftest import *  # noqa: F403\n"
                                          "from tests.conftest import pytest_collectreport, pytest_runtest_logreport,"
                                          " pytest_sessionfinish, pytest_terminal_summary, _no_ray_in_the_fast_tier  # noqa: F401\n")
    (tmp_path / "test_inner.py").write_text(textwrap.dedent(body))
    return tmp_path


@pytest.mark.parametrize(
    ("body", "allow", "expect_rc", "expect_text"),
    [
        # a test that skips on a missing package: the run fails and names the test and reason
        ("import pytest\ndef test_a():\n    pytest.skip('gtsam not installed')\n", None, 1, "test_a: gtsam not installed"),
        # the same with the user's explicit opt-out: listed, not failed
        ("import pytest\ndef test_a():\n    pytest.skip('gtsam not installed')\n", "1", 0, "EGOMONO4D_ALLOW_SKIPS=1"),
        # a module-level importorskip (collection skip) counts too
        ("import pytest\npytest.importorskip('no_such_module_egomono4d')\ndef test_a():\n    pass\n", None, 1,
         "no_such_module_egomono4d"),
        # the allow-list: CUDA-only
        ("import pytest\n@pytest.mark.skipif(True, reason='needs a CUDA device')\ndef test_a():\n    pass\n",
         None, 0, "1 skipped"),
        # a real failure is never hidden by the guard
        ("def test_a():\n    assert False\n", None, 1, "1 failed"),
    ],
    ids=["skip-fails", "opt-out", "collection-skip-fails", "cuda-allowed", "failure-kept"],
)
def test_guard_outcome(tmp_path, body, allow, expect_rc, expect_text):
    folder = _inner_suite(tmp_path, body)
    result = _pytest(["-rs", "test_inner.py"], cwd=folder,
                     env_extra={"EGOMONO4D_ALLOW_SKIPS": allow} if allow else None)
    out = result.stdout + result.stderr
    assert result.returncode == expect_rc, out
    assert expect_text in out, out


def test_suite_file_fails_when_gtsam_is_missing(tmp_path):
    """The README's test command on a real suite file, with gtsam hidden (a shadow package that
    raises ModuleNotFoundError, as an uninstalled one does): the run fails and names gtsam."""
    shadow = tmp_path / "shadow"
    (shadow / "gtsam").mkdir(parents=True)
    (shadow / "gtsam" / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'gtsam' (hidden by test_skip_guard)\", name='gtsam')\n"
    )
    target = "tests/egomono4d/reconstruction/test_pose_graph.py"
    hidden = _pytest([target], cwd=REPO_ROOT, pythonpath=[str(shadow)])
    out = hidden.stdout + hidden.stderr
    assert hidden.returncode == 1, out
    assert "gtsam" in out and "not on the allow-list" in out, out


def test_fast_tier_refuses_ray(tmp_path):
    """`make test-fast` (EGOMONO4D_TEST_FAST=1): a test that starts Ray fails and says how to move it."""
    folder = _inner_suite(tmp_path, "import ray\ndef test_a():\n    ray.init(address='local', num_cpus=1)\n")
    result = _pytest(["test_inner.py"], cwd=folder, env_extra={"EGOMONO4D_TEST_FAST": "1"})
    out = result.stdout + result.stderr
    assert result.returncode == 1 and "make test-fast runs no Ray" in out, out
