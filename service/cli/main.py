"""Entry point of the `egomono4d` console script.

Each command lives in its own module that exposes two functions:
    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int          # the process exit code
Modules are imported only when their command runs, so `egomono4d --help` stays fast and
a command's heavy imports (torch, ray) never slow down another's.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys

# command words -> (module, one-line help). Nested commands use a tuple of words.
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("demo",): ("service.cli.cmd_demo", "run the bundled demo end to end and write a report"),
    ("run",): ("service.cli.cmd_run", "run a job spec on a local Ray cluster"),
    ("submit",): ("service.cli.cmd_jobs", "submit a job spec to a Ray cluster (Ray Jobs API)"),
    ("status",): ("service.cli.cmd_jobs", "show the status of a submitted job"),
    ("logs",): ("service.cli.cmd_jobs", "print the logs of a submitted job"),
    ("stop",): ("service.cli.cmd_jobs", "stop a submitted job"),
    ("shards", "make"): ("service.cli.cmd_shards", "make clip shards from frame folders or videos"),
    ("shards", "synth"): ("service.cli.cmd_synth", "make synthetic RGB-D clip shards (exact depth + poses): the docs' data"),
    ("eval",): ("service.cli.cmd_eval", "evaluate outputs against ground truth (paper tables)"),
    ("pseudolabel",): ("service.pseudolabel.cmd_pseudolabel", "pseudo-label clip shards for training (kind: pseudolabel)"),
    ("train",): ("service.train.cmd_train", "train / fine-tune the network on Ray Train (kind: train)"),
    ("view",): ("service.cli.cmd_view", "4D view of one clip of an output"),
    ("export",): ("service.cli.cmd_export", "export outputs as COLMAP, PLY, TUM or depth PNGs"),
    ("ls",): ("service.cli.cmd_ls", "list an output's clips: status, size, residuals; quarantined shards"),
    ("inspect",): ("service.cli.cmd_inspect", "a clip shard's samples, members, sizes, and each clip validated"),
    ("report",): ("service.cli.cmd_report", "a markdown report (pictures, camera paths, clip table) of an output"),
    ("bench", "correspondence"): ("service.bench.correspondence", "flow/track/mask accuracy and speed"),
    ("bench", "consistency"): ("service.bench.consistency", "long clips: drift before/after refinement, track coverage"),
    ("bench", "fit"): ("service.bench.fit", "per-clip fitting vs ground truth: ATE, AbsRel, focal, ADE, time"),
    ("bench", "metrics"): ("service.bench.metrics", "time the paper's metrics on a synthetic sequence"),
    ("bench", "model"): ("service.bench.model", "forward_window speed and memory"),
    ("bench", "pipeline"): ("service.bench.pipeline", "pipeline efficiency, scaling, memory, bytes per frame"),
    ("bench", "tracks"): ("service.bench.tracks", "tracks over their span: tracks3d bytes, memory, track/lift CPU vs clip length"),
    ("bench", "control-plane"): ("service.bench.control_plane", "driver CPU and Ray calls per clip, clips/s one driver feeds"),
    ("bench", "train"): ("service.bench.train", "training on synthetic shards: losses, accuracy before/after, speed"),
    ("bench", "gpu-check"): ("service.bench.gpu_check", "one CUDA GPU: CUDA tests, parity, model, GMFlow, GPU job, training"),
}


def _load(module_name: str):
    return importlib.import_module(module_name)


def build_parser(load_modules: tuple[str, ...] | None = None) -> argparse.ArgumentParser:
    """Build the parser; only the command named by `load_modules` gets its full arguments."""
    parser = argparse.ArgumentParser(
        prog="egomono4d", description=__doc__.splitlines()[0],
        epilog="exit codes (every command; docs/operations.md): 0 everything ok, 1 shards quarantined, "
               "2 could not run (one line on stderr), 3 the job finished but clips failed")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for words, (module_name, help_text) in COMMANDS.items():
        if len(words) == 1:
            sub = top.add_parser(words[0], help=help_text)
        else:
            if words[0] not in groups:
                group_parser = top.add_parser(words[0], help=f"{words[0]} commands")
                groups[words[0]] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            sub = groups[words[0]].add_parser(words[1], help=help_text)
        sub.set_defaults(_module=module_name, _words=words)
        if load_modules is not None and words == load_modules:
            parser.set_defaults(_command_parser=sub)  # its usage, not the top-level one, on a bad flag
            module = _load(module_name)
            if hasattr(module, "add_arguments"):
                module.add_arguments(sub)
    return parser


def _unrecognized(command_parser: argparse.ArgumentParser, extra: list[str]) -> str:
    """'unrecognized arguments: --dryrun (did you mean --dry-run?)'."""
    flags = [o for a in command_parser._actions for o in a.option_strings]
    hints = []
    for word in extra:
        close = difflib.get_close_matches(word.split("=")[0], flags, n=1, cutoff=0.6) if word.startswith("-") else []
        hints.append(f"{word} (did you mean {close[0]}?)" if close else word)
    return "unrecognized arguments: " + " ".join(hints)


# What a command raises for bad user input it did not catch itself: one line and exit 2, never a traceback
# (EGOMONO4D_TRACEBACK=1 shows it). OSError: a path under a regular file, an existing file where a folder
# goes, a missing file; ShardFormatError: a file that is not a clip shard.
def _user_errors() -> tuple[type[BaseException], ...]:
    # torch / pyarrow (seconds): only once a command failed, so `egomono4d --help` stays instant
    from egomono4d.io.shard_codec import ShardFormatError

    return (OSError, ShardFormatError)


def _command_words(argv: list[str]) -> tuple[str, ...] | None:
    for words in COMMANDS:
        if tuple(argv[: len(words)]) == words:
            return words
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    words = _command_words(argv)
    parser = build_parser(words)
    args, extra = parser.parse_known_args(argv)
    if extra:
        command_parser = getattr(args, "_command_parser", None) or parser
        command_parser.error(_unrecognized(command_parser, extra))  # exits 2 with the command's usage
    if not getattr(args, "_module", None):
        parser.print_help()
        return 0 if not argv else 2
    module = _load(args._module)
    try:
        return int(module.run(args) or 0)
    except _user_errors() as exc:
        if os.environ.get("EGOMONO4D_TRACEBACK"):
            raise
        detail = str(exc) if isinstance(exc, OSError) and exc.filename is None else \
            f"{exc.strerror or exc}: {exc.filename!r}" if isinstance(exc, OSError) else str(exc)
        print(f"error: {' '.join(args._words)}: {detail}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
