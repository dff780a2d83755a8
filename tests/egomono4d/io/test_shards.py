"""Input shard listing: brace ranges and lists, globs, missing patterns, shard ids."""

from __future__ import annotations

import pytest

from egomono4d.io import expand_braces, list_shards, shard_id


def test_expand_braces():
    assert expand_braces("a-{000..002}.tar") == ["a-000.tar", "a-001.tar", "a-002.tar"]
    assert sorted(expand_braces("{x,y}/s-{8..10}.tar")) == ["x/s-10.tar", "x/s-8.tar", "x/s-9.tar", "y/s-10.tar", "y/s-8.tar", "y/s-9.tar"]
    with pytest.raises(ValueError, match="empty"):
        expand_braces("a-{5..1}.tar")


def test_list_shards(tmp_path):
    for i in range(3):
        (tmp_path / f"s-{i:03d}.tar").write_bytes(b"x")
    assert list_shards([f"{tmp_path}/*.tar"]) == [f"{tmp_path}/s-{i:03d}.tar" for i in range(3)]
    assert list_shards([f"{tmp_path}/s-{{000..001}}.tar", f"{tmp_path}/s-000.tar"]) == [
        f"{tmp_path}/s-000.tar", f"{tmp_path}/s-001.tar"]
    with pytest.raises(FileNotFoundError, match="matches no file"):
        list_shards([f"{tmp_path}/nothing-*.tar"])


def test_shard_id_unique_across_folders():
    a, b = shard_id("/x/train-000000.tar"), shard_id("/y/train-000000.tar")
    assert a != b and a.startswith("train-000000-") and len(a.split("-")[-1]) == 8
