"""A real S3 protocol server on localhost for the object-storage tests: moto's standalone server.

`s3_server` (session): `moto.server.ThreadedMotoServer` on 127.0.0.1 at a free port, started and
stopped by the suite. Credentials and the endpoint reach s3fs/botocore ONLY through the
environment, set for the fixture's lifetime and restored afterwards (never through a spec):
`AWS_ACCESS_KEY_ID` / `AWS_SECRET_ACCESS_KEY` (dummy), `AWS_DEFAULT_REGION`, and
`AWS_ENDPOINT_URL` (botocore ≥ 1.31 reads it for every client, so `s3fs` and `pyarrow` via fsspec
find the server with plain `s3://bucket/key` URLs). Subprocesses (e.g. `egomono4d run`) and the
Ray cluster they start inherit the same environment.

`s3_bucket` (function): a fresh, empty bucket name on that server (`s3://<name>/...`).
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import pytest


@dataclass
class S3Server:
    endpoint: str
    env: dict[str, str]

    def make_bucket(self, name: str | None = None) -> str:
        import fsspec

        name = name or f"b-{uuid.uuid4().hex[:12]}"
        fsspec.filesystem("s3").mkdir(name)
        return name


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _clear_s3fs_cache() -> None:
    try:
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()
    except ImportError:
        pass


@pytest.fixture(scope="session")
def s3_server() -> Iterator[S3Server]:
    pytest.importorskip("s3fs", reason="s3fs is in the `s3`/`test` extras")
    server_module = pytest.importorskip("moto.server", reason="moto[server] is in the `test` extra")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # no access log per request
    port = _free_port()
    server = server_module.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ACCESS_KEY_ID": "moto-test-key",
        "AWS_SECRET_ACCESS_KEY": "moto-test-secret",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_EC2_METADATA_DISABLED": "true",
    }
    saved = {name: os.environ.get(name) for name in (*env, "AWS_SESSION_TOKEN", "AWS_PROFILE")}
    for name in ("AWS_SESSION_TOKEN", "AWS_PROFILE"):
        os.environ.pop(name, None)
    os.environ.update(env)
    _clear_s3fs_cache()
    try:
        yield S3Server(endpoint=endpoint, env=env)
    finally:
        _clear_s3fs_cache()
        server.stop()
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@pytest.fixture
def s3_bucket(s3_server: S3Server) -> str:
    return s3_server.make_bucket()
