"""Issue 20 item 10: what a local head started as docs/operations.md shows listens on. The dashboard / Jobs API
is on loopback only; Ray 2.60's gRPC servers (GCS, raylet, agents, workers) bind every interface whatever
`--node-ip-address` says — docs/operations.md ("Ports a local head exposes") names each of those processes,
and this test fails when a process listens beyond loopback that the docs do not name."""

from __future__ import annotations

import ipaddress
import os
import re
from pathlib import Path
from urllib.parse import urlparse

from tests.service.cli.live_head import _own_pids

REPO = Path(__file__).resolve().parents[3]
LOOPBACK = ("127.0.0.1", "::1", "::ffff:7f00:1")


def _name(pid: int) -> str:
    """The process as `ps` shows it: Ray workers' titles (`ray::IDLE`), else the program (`raylet`, `python`)."""
    argv0 = (Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0] or b"?").decode(errors="replace")
    if argv0.startswith("ray::"):
        return argv0.split(" ")[0]
    name = Path(argv0.split(" ")[0]).name
    return "python" if name.startswith("python") else name


def _address(hex_addr: str) -> str:
    """/proc/net/tcp{,6} local address (little-endian hex words) -> its text form."""
    if len(hex_addr) == 8:
        return str(ipaddress.IPv4Address(bytes.fromhex(hex_addr)[::-1]))
    words = [bytes.fromhex(hex_addr[i:i + 8])[::-1] for i in range(0, 32, 8)]
    return str(ipaddress.IPv6Address(b"".join(words)))


def _listening(pids: list[int]) -> list[tuple[str, str, int]]:
    """(process name, address, port) of every listening TCP socket of `pids` (read from /proc, no psutil)."""
    listening = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A":  # TCP_LISTEN
                addr, port = fields[1].split(":")
                listening[fields[9]] = (_address(addr), int(port, 16))
    out = []
    for pid in pids:
        try:
            inodes = [os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")]
            name = _name(pid)
        except OSError:
            continue
        for link in inodes:
            inode = link[len("socket:["):-1] if link.startswith("socket:[") else None
            if inode in listening:
                out.append((name, *listening[inode]))
    return out


def _documented_section() -> str:
    docs = (REPO / "docs" / "operations.md").read_text()
    match = re.search(r"### Ports a local head exposes\n(.*?)(?:\n#{2,3} |\Z)", docs, re.S)
    assert match, "docs/operations.md has no 'Ports a local head exposes' section"
    return match.group(1)


def test_dashboard_on_loopback_and_every_other_listener_documented(live_head):
    sockets = _listening(_own_pids(live_head))
    assert sockets, "found no listening socket of the head"
    dashboard = urlparse(live_head.address).port
    on_dashboard = [s for s in sockets if s[2] == dashboard]
    assert on_dashboard and all(ip in LOOPBACK for _, ip, _ in on_dashboard), on_dashboard
    exposed = sorted({name for name, ip, _ in sockets if ip not in LOOPBACK})
    section = _documented_section()
    undocumented = [name for name in exposed if f"`{name}`" not in section]
    assert not undocumented, f"listening beyond loopback but not in the docs: {undocumented} (all: {sockets})"
