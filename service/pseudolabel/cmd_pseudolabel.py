"""`egomono4d pseudolabel SPEC`: pseudo-label clip shards (a `kind: pseudolabel` spec) on the service runtime
(a local Ray cluster, or `--address`), exactly like `egomono4d run` runs a reconstruction — the same
options, `--dry-run` (inputs, a few clips decoded, the plan against the cluster, the output's writability)
and exit codes.

Exit codes (docs/operations.md): 0 every clip labelled; 1 some shard quarantined; 2 bad spec or inputs, an
unwritable output, a plan the cluster cannot schedule, another driver holding the output's lease, or an output
of another spec (one line on stderr); 3 clips failed (`--allow-failed-clips` accepts some). Rerunning resumes.
"""

from __future__ import annotations

import argparse

from jobs.pseudolabel import load_pseudolabel_spec
from service.cli.cmd_run import add_arguments as run_arguments
from service.cli.cmd_run import load_and_run


def add_arguments(parser: argparse.ArgumentParser) -> None:
    run_arguments(parser)
    for action in parser._actions:
        if action.dest == "spec":
            action.help = "pseudolabel spec (YAML or JSON, `kind: pseudolabel`)"


def run(args: argparse.Namespace) -> int:
    return load_and_run(args, load_pseudolabel_spec)  # the same preflight, dry run, progress, summary and exit codes
