"""Refuse job specs that embed credentials: credentials come from the environment or the fsspec config only.

A spec file is copied into outputs (`job.json`), uploaded with `egomono4d submit`, checked into
repositories and printed in logs, so it must never hold a secret. Every spec kind is read through
`jobs.spec.read_spec_source`, which calls `refuse_embedded_secrets` on the raw mapping before
validation (and `load_spec` again after `--set` overrides). What is refused, at any depth:

- a field whose name is a credential (`key`, `secret`, `token`, `password`, `aws_secret_access_key`,
  `access_key_id`, `client_secret`, `account_key`, `sas_token`, `private_key`, … — case and `-`/`_`
  insensitive) holding a non-empty value; gcsfs' non-secret `token` modes (`anon`, `google_default`,
  `cloud`, `browser`) are allowed;
- a URL with a password in it (`s3://AKIA…:secret@bucket/…`, `https://user:pass@host/…`);
- a URL query that carries a signature or token (`X-Amz-Signature`, `X-Amz-Credential`, `sig`,
  `access_token`, …: presigned / SAS URLs);
- anything that looks like an AWS access key id (`AKIA…`/`ASIA…` + 16 characters).

The error names the field (dotted path, list indices in brackets) and never echoes the value.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from jobs.errors import SpecError

_SECRET_NAMES = {
    "key", "secret", "token", "password", "passwd", "pwd", "apikey", "accesskey", "accesskeyid", "secretkey",
    "secretaccesskey", "sessiontoken", "securitytoken", "awsaccesskeyid", "awssecretaccesskey", "awssessiontoken",
    "awssecuritytoken", "clientsecret", "privatekey", "privatekeyid", "accountkey", "sastoken", "credential",
    "credentials", "refreshtoken", "accesstoken", "authtoken", "bearertoken", "connectionstring",
}  # fmt: skip
_NON_SECRET_TOKENS = {"anon", "google_default", "cloud", "browser"}  # gcsfs `token=` modes, no secret in them
_SECRET_QUERY = {
    "x-amz-signature", "x-amz-credential", "x-amz-security-token", "x-goog-signature", "x-goog-credential",
    "sig", "signature", "access_token", "token", "password", "secret", "key",
}  # fmt: skip
_AWS_KEY_ID = re.compile(r"(?<![A-Z0-9])(AKIA|ASIA)[A-Z0-9]{16}(?![A-Z0-9])")
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_URL_PASSWORD = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://[^@\s/]*:[^@\s]*@")  # also an unescaped '/' in it


def _normal(name: str) -> str:
    return re.sub(r"[-_\s.]", "", name).lower()


def _join(path: str, part: str | int) -> str:
    if isinstance(part, int):
        return f"{path}[{part}]"
    return f"{path}.{part}" if path else str(part)


def _walk(node: Any, path: str = "") -> Iterator[tuple[str, str | None, Any]]:
    """(dotted path, field name or None for list items, value) of every node below `node`."""
    if isinstance(node, dict):
        for name, value in node.items():
            child = _join(path, str(name))
            yield child, str(name), value
            yield from _walk(value, child)
    elif isinstance(node, (list, tuple)):
        for index, value in enumerate(node):
            child = _join(path, index)
            yield child, None, value
            yield from _walk(value, child)


def _string_problem(text: str) -> str | None:
    if _AWS_KEY_ID.search(text):
        return "holds what looks like an AWS access key id"
    if _URL.match(text):
        try:
            parts = urlsplit(text)
        except ValueError:
            return None
        if parts.password or _URL_PASSWORD.match(text):
            return "is a URL with a password (user:password@) in it"
        if parts.username and parts.scheme in ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl"):
            return "is an object-store URL with credentials (…@bucket) in it"
        for name, _value in parse_qsl(parts.query, keep_blank_values=True):
            if name.lower() in _SECRET_QUERY:
                return f"is a URL whose query carries a credential ({name}=…: a presigned or SAS URL)"
    return None


def find_embedded_secrets(data: Any) -> list[str]:
    """`"<field path>: <what is wrong>"` for every credential embedded in a spec mapping (empty: none)."""
    problems = []
    for path, name, value in _walk(data):
        if name is not None and _normal(name) in _SECRET_NAMES:
            empty = value is None or value is False or (isinstance(value, (str, dict, list)) and not value)
            gcs_mode = _normal(name) == "token" and isinstance(value, str) and value in _NON_SECRET_TOKENS
            if not (empty or gcs_mode):
                problems.append(f"{path}: field {name!r} is a credential")
                continue
        if isinstance(value, str):
            problem = _string_problem(value)
            if problem:
                problems.append(f"{path}: {problem}")
    return problems


def refuse_embedded_secrets(data: Any, what: str = "job spec") -> None:
    """Raise `jobs.spec.SpecError` naming every field that embeds a credential (values never shown)."""
    problems = find_embedded_secrets(data)
    if problems:
        raise SpecError(
            f"{what} embeds credentials (refused; the value is not shown):\n  " + "\n  ".join(problems)
            + "\n  Credentials come only from the environment (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, "
            "GOOGLE_APPLICATION_CREDENTIALS, ...) or the fsspec config (~/.config/fsspec/*.json, FSSPEC_* "
            "variables); see docs/operations.md, 'Object storage'."
        )
