"""Docs as tests (tests/docs/doc_blocks.py says how each block is treated): the README's, the quickstart's,
docs/operations.md's and docs/job-spec.md's blocks are EXECUTED on tiny data in one sandbox shared by the
session; every other block is checked against the program (its commands parsed by the CLI's own parser, its
imports executed, its specs validated) — so a disagreement between the docs and the program fails CI. Blocks
marked `# needs: …` on their first line (a cluster, a GPU, a dataset on disk, minutes) are not run: the runner
lists them with their reason at the end of the session (tests/docs/conftest.py) and parse-checks them."""

from __future__ import annotations

import contextlib
import glob
import io
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.docs.doc_blocks import EXECUTED, REPO, Block, blocks, cli_argv, commands, in_process_argv

ALL = blocks()
CHECKED = [b for b in ALL if b.mode in ("check", "needs")]
RUN = [b for b in ALL if b.mode == "run"]
SETUP = "docs/quickstart.md"  # its first block makes the sandbox's shards and out/quickstart
TIMINGS: dict[str, float] = {}  # wall seconds per executed command (tests/docs/conftest.py prints them)

pytestmark = pytest.mark.ray


def test_the_runner_finds_the_blocks_and_every_marked_block_says_why():
    docs = {b.doc for b in ALL}
    assert set(EXECUTED) <= docs
    for doc in EXECUTED:
        assert any(b.doc == doc and b.mode == "run" for b in ALL), f"{doc}: no block is executed"
    for b in ALL:
        assert b.mode != "needs" or len(b.reason) > 10, f"{b.id}: a block marked `# needs:` says what it needs"


# -- the parse check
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
    if block.lang in ("bash", "sh", "shell"):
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


# -- execution
@contextlib.contextmanager
def _in(folder: Path):
    before = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(before)


def _expand(argv: list[str], command: str) -> list[str]:
    """What bash does to the unquoted globs of a command line (`--frames shards/*.tar`), in the current folder."""
    out = []
    for word in argv:
        quoted = f"'{word}'" in command or f'"{word}"' in command
        matches = sorted(glob.glob(word)) if not quoted and any(c in word for c in "*?[") else []
        out += matches or [word]
    return out


def run_command(command: str, sandbox: Path, timings: dict) -> str | None:
    """Run one documented command in `sandbox`; None when it exited 0, else what went wrong."""
    t0 = time.perf_counter()
    argv = in_process_argv(command)
    try:
        if argv is not None:
            from service.cli.main import main

            out, err = io.StringIO(), io.StringIO()
            with _in(sandbox), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = main(_expand(argv, command))
                except SystemExit as exit_:  # argparse: a bad flag
                    code = exit_.code if isinstance(exit_.code, int) else 2
            return None if code == 0 else f"`{command}` exited {code}:\n{err.getvalue()[-3000:]}{out.getvalue()[-1500:]}"
        env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        proc = subprocess.run(["bash", "-c", command], cwd=sandbox, env=env, capture_output=True, text=True,
                              timeout=600)
        return None if proc.returncode == 0 else \
            f"`{command}` exited {proc.returncode}:\n{proc.stderr[-3000:]}{proc.stdout[-1500:]}"
    finally:
        timings[command] = time.perf_counter() - t0


def run_block(block: Block, sandbox: Path, timings: dict) -> list[str]:
    problems = []
    if block.lang in ("bash", "sh", "shell"):
        for command in commands(block.text):
            problem = run_command(command, sandbox, timings)
            if problem:
                problems.append(problem)
                break  # the commands after it build on it
    elif block.lang == "python":
        with _in(sandbox), contextlib.redirect_stdout(io.StringIO()):
            try:
                exec(compile(block.text, block.id, "exec"), {"__name__": "__doc_block__"})
            except Exception as exc:  # the snippet as a user would paste it
                problems.append(f"{type(exc).__name__}: {exc}")
    elif block.lang in ("yaml", "yml"):
        problem = _check_yaml(block.text)
        if problem:
            problems.append(problem)
        if block.file:
            (sandbox / block.file).write_text(block.text)
    return problems


@pytest.fixture(scope="session")
def docs_sandbox(ray_cluster, tmp_path_factory):
    """The ONE folder every executed block runs in: the repository's `jobs/`, then the quickstart's first block
    (synthetic shards -> `shards/`, the quickstart job -> `out/quickstart`, and the ways to look at it) — run
    once here, its outcome checked by its own test."""
    root = tmp_path_factory.mktemp("docs")
    shutil.copytree(REPO / "jobs", root / "jobs", ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    setup = next(b for b in RUN if b.doc == SETUP and b.lang == "bash")
    problems = run_block(setup, root, TIMINGS)
    return {"root": root, "setup": setup, "setup_problems": problems, "timings": TIMINGS}


@pytest.mark.parametrize("block", RUN, ids=[b.id for b in RUN])
def test_executed_block_runs_on_tiny_data(block, docs_sandbox):
    if block is docs_sandbox["setup"]:
        problems = docs_sandbox["setup_problems"]
    else:
        problems = run_block(block, docs_sandbox["root"], docs_sandbox["timings"])
    assert not problems, f"{block.id}: " + "\n".join(problems)

