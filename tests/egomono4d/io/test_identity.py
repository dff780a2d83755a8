"""Shard identity and provenance (issue 9, items 3 and 6): one identity per file whatever the
spelling, a fingerprint that tells a changed input, content hashes of weight files."""

from __future__ import annotations

import hashlib
import os

import pytest

from egomono4d.io import canonical_url, dedupe_shard_urls, file_sha256, shard_fingerprint, shard_id
from egomono4d.io import identity as identity_mod


def test_same_shard_under_every_spelling_is_one_identity(tmp_path, monkeypatch):
    """Old behaviour: shard id = SHA-1 of the URL string, so `file://x` and `x` were two shards."""
    (tmp_path / "d").mkdir()
    real = tmp_path / "d" / "train-000000.tar"
    real.write_bytes(b"tar bytes")
    link = tmp_path / "link.tar"
    os.symlink(real, link)
    monkeypatch.chdir(tmp_path)
    spellings = [str(real), f"file://{real}", "d/train-000000.tar", "./d/../d/train-000000.tar", str(link),
                 f"file://{link}"]
    assert {canonical_url(u) for u in spellings} == {os.path.realpath(real)}
    assert len({shard_id(u) for u in spellings}) == 1
    assert shard_id(str(real)).startswith("train-000000-")
    assert dedupe_shard_urls(spellings) == [str(real)]
    assert len({shard_fingerprint(u) for u in spellings}) == 1
    # different folders, same file name: different shards
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "train-000000.tar").write_bytes(b"x")
    assert shard_id("e/train-000000.tar") != shard_id(str(real))


def test_object_store_spellings():
    assert canonical_url("s3a://bucket/shards/a.tar") == canonical_url("s3://bucket/shards/a.tar") == \
        "s3://bucket/shards/a.tar"
    assert canonical_url("s3n://bucket/shards/a.tar") == "s3://bucket/shards/a.tar"
    assert canonical_url("gcs://b/a.tar") == canonical_url("gs://b/a.tar") == "gs://b/a.tar"
    assert canonical_url("memory://b/a.tar") == canonical_url("memory:///b/a.tar")
    assert shard_id("s3a://bucket/shards/a.tar") == shard_id("s3://bucket/shards/a.tar")


def test_fingerprint_changes_with_the_input(tmp_path):
    p = tmp_path / "s.tar"
    p.write_bytes(b"a" * 10)
    fp = shard_fingerprint(str(p))
    assert fp.startswith("size=10;mtime_ns=")
    p.write_bytes(b"a" * 11)
    assert shard_fingerprint(str(p)) != fp
    os.utime(p, ns=(1, 2))
    assert shard_fingerprint(str(p)) == "size=11;mtime_ns=2"
    import fsspec

    fs = fsspec.filesystem("memory")
    fs.pipe("/fp/s.tar", b"xyz")
    assert shard_fingerprint("memory://fp/s.tar").startswith("size=3;")
    with pytest.raises(FileNotFoundError):
        shard_fingerprint(str(tmp_path / "missing.tar"))


def test_weight_hash_is_of_contents_and_computed_once(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOMONO4D_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(identity_mod, "_HASHES", {})
    opened = []
    real_open = identity_mod.fsspec.open

    def spy(url, *a, **k):
        opened.append(url)
        return real_open(url, *a, **k)

    monkeypatch.setattr(identity_mod.fsspec, "open", spy)
    w = tmp_path / "weights.safetensors"
    w.write_bytes(b"\x01" * 1000)
    expected = hashlib.sha256(b"\x01" * 1000).hexdigest()
    assert file_sha256(str(w)) == expected
    assert file_sha256(f"file://{w}") == expected and len(opened) == 1  # second spelling: cached
    monkeypatch.setattr(identity_mod, "_HASHES", {})  # a new process: the disk cache answers
    assert file_sha256(str(w)) == expected and len(opened) == 1
    # same path, new contents -> the hash follows the contents (old behaviour: hashed the path)
    w.write_bytes(b"\x02" * 1001)
    assert file_sha256(str(w)) == hashlib.sha256(b"\x02" * 1001).hexdigest() and len(opened) == 2
