"""Docs as tests: every fenced block of README.md and docs/*.md is checked (tests/docs/doc_blocks.py says how) —
so a disagreement between the docs and the program (a flag that does not exist, a required `--out` the docs
omit, a moved module in a snippet, a spec field that is not there) fails CI. Blocks marked
`<!-- doctest: run -->` are executed on tiny data; blocks marked `<!-- doctest: skip REASON -->` (a cluster, a
GPU, the whole suite) are listed with their reason and not run."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.docs.doc_blocks import REPO, blocks, cli_argv, commands

ALL = blocks()
CHECKED = [b for b in ALL if b.mode == "check"]
RUN = [b for b in ALL if b.mode == "run"]


def test_the_runner_finds_the_blocks_and_every_skip_has_a_reason():
    docs = {b.doc for b in ALL}
    assert {"README.md", "docs/quickstart.md", "docs/operations.md"} <= docs
    assert RUN, "no block is executed"
    for b in ALL:
        assert b.mode != "skip" or len(b.reason) > 10, f"{b.id}: a skipped block says why"


def _parse(argv: list[str]) -> str | None:
    """None when the CLI's own parser accepts `argv`, else what it said."""
    from service.cli.main import _command_words, build_parser

    words = _command_words(argv)
    if words is None:
        return f"no command {' '.join(argv[:2])!r}"
    parser = build_parser(words)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            args, extra = parser.parse_known_args(argv)
    except SystemExit as exit_:
        return None if exit_.code == 0 else err.getvalue().strip().splitlines()[-1]
    if extra:
        return f"unrecognized arguments: {' '.join(extra)}"
    if not getattr(args, "_module", None):
        return "no command"
    return None


def _check_yaml(text: str) -> str | None:
    from jobs.evaluate import load_evaluate_spec
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.spec import SpecError, load_spec
    from jobs.train import load_train_spec

    data = yaml.safe_load(text)
    if not isinstance(data, dict) or not ("kind" in data or "inputs" in data):
        return None  # not a job spec (a config fragment, a manifest)
    loader = {"reconstruct": load_spec, "pseudolabel": load_pseudolabel_spec, "train": load_train_spec,
              "evaluate": load_evaluate_spec}.get(data.get("kind", "reconstruct"))
    if loader is None:
        return None
    if loader is load_spec:
        data.setdefault("model", {}).setdefault("allow_random_weights", True)  # fragments leave weights out
    try:
        loader(data)
    except SpecError as exc:
        return str(exc)
    return None


def _check_python(text: str, where: str) -> str | None:
    try:
        compile(text, where, "exec")
    except SyntaxError as exc:
        return f"syntax error: {exc}"
    imports = [ln.strip() for ln in text.splitlines() if (ln.strip().startswith(("import ", "from ")) and " import " in
               ln) or ln.strip().startswith("import ")]
    for line in imports:
        try:
            exec(line, {})
        except ImportError as exc:
            return f"{line!r}: {exc}"
    return None


@pytest.mark.parametrize("block", CHECKED, ids=[b.id for b in CHECKED])
def test_documented_block_agrees_with_the_program(block):
    problems = []
    if block.lang in ("bash", "sh", "shell", ""):
        for command in commands(block.text):
            argv = cli_argv(command)
            if argv is not None:
                problem = _parse(argv)
                if problem:
                    problems.append(f"`{command}`: {problem}")
    elif block.lang == "python":
        problem = _check_python(block.text, block.id)
        if problem:
            problems.append(problem)
    elif block.lang in ("yaml", "yml"):
        problem = _check_yaml(block.text)
        if problem:
            problems.append(problem)
    assert not problems, f"{block.id}: " + "; ".join(problems)


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    """A folder like a fresh checkout's working dir for the executed blocks: `jobs/` (the ready specs) and
    `../shared/data` (the real sample frames, when the shared folder is there)."""
    root = tmp_path_factory.mktemp("docs")
    shutil.copytree(REPO / "jobs", root / "jobs", ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    return root


@pytest.mark.parametrize("block", RUN, ids=[b.id for b in RUN])
def test_executed_block_runs_on_tiny_data(block, sandbox):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               EGOMONO4D_SHARED=os.environ.get("EGOMONO4D_SHARED", str(REPO.parent / "shared")))
    if block.lang == "python":
        proc = subprocess.run([sys.executable, "-c", block.text], cwd=sandbox, env=env, capture_output=True,
                              text=True, timeout=600)
        assert proc.returncode == 0, f"{block.id}: {proc.stderr[-2000:]}"
        return
    for command in commands(block.text):
        proc = subprocess.run(command, shell=True, cwd=sandbox, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, f"{block.id}: `{command}` exited {proc.returncode}:\n{proc.stderr[-3000:]}"
