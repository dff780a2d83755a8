"""`egomono4d submit SPEC --address URL`, `status JOB`, `logs JOB`, `stop JOB` — the Ray Jobs API.

The submitted entrypoint is the same command as a local run (`egomono4d run SPEC --address auto`),
so a job behaves identically on a laptop and on a cluster. With Ray's token auth on, the client
sends the token from `RAY_AUTH_TOKEN` or `~/.ray/auth_token` (RAY_AUTH_MODE=token is set for you
when either is there).

Exit codes: `submit` 0 when the job succeeded (or, with `--no-wait`, was accepted), 1 when it
failed or was stopped, 2 for a bad spec or an unreachable API. `status` 0 for a pending, running
or succeeded job, 1 for a failed or stopped one, 2 for an unknown job or an unreachable API.
`logs` 0 (2: unknown job). `stop` 0 when a stop was requested, 1 when the job had already ended,
2 for an unknown job.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shlex
import sys
from pathlib import Path

from jobs.errors import SpecError
from service.cli.cmd_run import parse_overrides

DEFAULT_ADDRESS = "http://127.0.0.1:8265"
FAILED_STATES = ("FAILED", "STOPPED")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    words = parser.get_default("_words") or ()
    parser.add_argument("--address", default=os.environ.get("RAY_ADDRESS", DEFAULT_ADDRESS),
                        help=f"Ray dashboard / Jobs API address (default $RAY_ADDRESS or {DEFAULT_ADDRESS})")
    if words == ("submit",):
        parser.add_argument("spec", help="job spec (YAML or JSON); uploaded with the working dir")
        parser.add_argument("--working-dir", default=None,
                            help="uploaded as the job's working dir (default: the spec's folder)")
        parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="spec override")
        parser.add_argument("--submission-id", default=None,
                            help="the job's id on the cluster (default: one the Jobs API makes up, printed)")
        parser.add_argument("--no-wait", action="store_true", help="return after submitting")
    else:
        parser.add_argument("job", help="the submission id printed by `egomono4d submit`")
        if words == ("logs",):
            parser.add_argument("--follow", action="store_true", help="stream the logs until the job ends")


def _client(address: str):
    token = Path.home() / ".ray" / "auth_token"
    if os.environ.get("RAY_AUTH_TOKEN") or token.exists():
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    from ray.job_submission import JobSubmissionClient  # seconds, and only once RAY_AUTH_MODE is set

    return JobSubmissionClient(address)


def entrypoint(spec_path: str, overrides: list[str]) -> str:
    """The command the cluster runs: the CLI's own `run`, attached to the cluster."""
    parts = ["egomono4d", "run", spec_path, "--address", "auto", "--no-progress"]
    for item in overrides:
        parts += ["--set", item]
    return " ".join(shlex.quote(p) for p in parts)


def _state(status) -> str:
    """`JobStatus.FAILED` / `"FAILED"` → `"FAILED"`."""
    return str(getattr(status, "value", status)).rsplit(".", 1)[-1]


def _follow(client, job_id: str) -> None:
    async def follow():
        async for lines in client.tail_job_logs(job_id):
            print(lines, end="", flush=True)

    asyncio.run(follow())


def _unknown_job(exc: Exception) -> bool:
    text = str(exc)
    return "404" in text or "does not exist" in text


def _check_spec(args: argparse.Namespace) -> str | None:
    """The local check `submit` makes before it builds a Jobs client: None, or the one-line reason the
    spec (with its `--set` overrides) cannot run (the same refusal `egomono4d run` gives)."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from jobs.spec import load_spec

    try:
        load_spec(args.spec, parse_overrides(args.set))  # fail fast, locally, with field names
    except (SpecError, ValueError) as exc:
        return str(exc)
    return None


def _submit(client, args: argparse.Namespace) -> int:
    spec_path = Path(args.spec).resolve()
    working_dir = Path(args.working_dir).resolve() if args.working_dir else spec_path.parent
    try:
        relative = spec_path.relative_to(working_dir)
    except ValueError:
        print(f"error: spec {spec_path} is not inside --working-dir {working_dir}", file=sys.stderr)
        return 2
    job_id = client.submit_job(
        entrypoint=entrypoint(str(relative), args.set),
        runtime_env={"working_dir": str(working_dir)},
        submission_id=args.submission_id,
    )
    print(job_id, flush=True)
    if args.no_wait:
        return 0
    _follow(client, job_id)
    state = _state(client.get_job_status(job_id))
    print(f"job {job_id}: {state}")
    return 0 if state == "SUCCEEDED" else 1


def run(args: argparse.Namespace) -> int:
    words = tuple(args._words)
    if words == ("submit",):
        problem = _check_spec(args)  # before any connection: a bad spec is a bad spec, not an unreachable API
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
    try:
        client = _client(args.address)
    except Exception as exc:  # connection refused, bad address, auth
        print(f"error: cannot reach the Ray Jobs API at {args.address}: {exc}", file=sys.stderr)
        return 2
    try:
        if words == ("submit",):
            return _submit(client, args)
        if words == ("status",):
            info = client.get_job_info(args.job)
            state = _state(info.status)
            print(f"{args.job}: {state}" + (f" ({info.message})" if info.message else ""))
            return 1 if state in FAILED_STATES else 0
        if words == ("logs",):
            if args.follow:
                _follow(client, args.job)
            else:
                print(client.get_job_logs(args.job), end="")
            return 0
        if words == ("stop",):
            stopped = client.stop_job(args.job)
            print(f"{args.job}: {'stop requested' if stopped else 'not running (already ended)'}")
            return 0 if stopped else 1
    except RuntimeError as exc:  # the Jobs API answers errors as RuntimeError("Request failed with status code …")
        if _unknown_job(exc):
            print(f"error: no job {getattr(args, 'job', '')!r} at {args.address}", file=sys.stderr)
        else:
            print(f"error: {' '.join(words)}: {exc}", file=sys.stderr)
        return 2
    print(f"error: unknown jobs command {words}", file=sys.stderr)
    return 2
