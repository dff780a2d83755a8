"""The doc runner's report at the end of a session: every block it did not run, with what it needs (the docs'
`# needs:` line — listed, never a pytest skip), and what the executed commands cost."""

from __future__ import annotations

import sys


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    docs = sys.modules.get("tests.docs.test_docs")
    if docs is None:
        return
    needs = [b for b in docs.ALL if b.mode == "needs"]
    write = terminalreporter.write_line
    terminalreporter.section("doc blocks not run (each says what it needs)")
    for b in needs:
        write(f"{b.id}: needs {b.reason}")
    if docs.TIMINGS:
        terminalreporter.section("doc commands executed")
        for command, seconds in sorted(docs.TIMINGS.items(), key=lambda kv: -kv[1])[:12]:
            write(f"{seconds:7.1f} s  {command[:100]}")
        write(f"{sum(docs.TIMINGS.values()):7.1f} s  in all, {len(docs.TIMINGS)} command(s)")
