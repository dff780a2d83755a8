"""Every flag and argument of every command has a help text (issue 20 item 7: `--format`, `--frame-format` and
`--submission-id` had none), read off the CLI's own parsers — what `egomono4d COMMAND --help` prints."""

from __future__ import annotations

import argparse

from service.cli.main import COMMANDS, build_parser


def _command_parser(words):
    parser = build_parser(words)
    return parser.get_default("_command_parser")


def test_every_argument_of_every_command_has_help():
    """The user's commands (the `bench` figures' flags are their owners' and listed on the board)."""
    missing = []
    for words in [w for w in COMMANDS if w[0] != "bench"]:
        sub = _command_parser(words)
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not (action.help or "").strip() or action.help == argparse.SUPPRESS:
                missing.append(f"egomono4d {' '.join(words)} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, "no help text: " + "; ".join(missing)


def test_the_three_flags_the_issue_names_say_what_they_do():
    helps = {}
    for words, flag in ((("shards", "make"), "--frame-format"), (("export",), "--format"),
                        (("submit",), "--submission-id")):
        sub = _command_parser(words)
        helps[flag] = next(a.help for a in sub._actions if flag in a.option_strings)
    assert "png" in helps["--frame-format"] and "mp4" in helps["--frame-format"]
    assert "colmap" in helps["--format"]
    assert "id" in helps["--submission-id"]
