"""A spec that embeds credentials is refused naming the field (value never echoed); credentials-free specs pass."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from jobs.evaluate import load_evaluate_spec
from jobs.secrets import find_embedded_secrets
from jobs.spec import SpecError, load_spec

REPO = Path(__file__).resolve().parents[2]
FAKE_KEY_ID = "AKIA" + "ABCDEFGHIJKLMNOP"  # built at run time so no scanner mistakes the test for a leak
FAKE_SECRET = "wJalrXUtnFEMI/K7MDENG/bPxRfiCYzzzzzzzzzz"


def _spec(**extra) -> dict:
    data = {"inputs": {"shards": ["s3://bucket/shards/*.tar"]}, "output": {"url": "s3://bucket/out"}}
    data.update(extra)
    return data


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d["inputs"].update(shards=[f"s3://{FAKE_KEY_ID}:{FAKE_SECRET}@bucket/x.tar"]), "inputs.shards[0]"),
        (lambda d: d["output"].update(url=f"https://user:{FAKE_SECRET}@host/out"), "output.url"),
        (lambda d: d["output"].update(storage_options={"key": "abc", "secret": FAKE_SECRET}),
         "output.storage_options.secret"),
        (lambda d: d["inputs"].update(storage_options={"client_kwargs": {"aws_secret_access_key": FAKE_SECRET}}),
         "inputs.storage_options.client_kwargs.aws_secret_access_key"),
        (lambda d: d["output"].update(url=f"s3://bucket/out?X-Amz-Signature=abc&X-Amz-Credential={FAKE_KEY_ID}"),
         "output.url"),
        (lambda d: d.update(name=f"run-{FAKE_KEY_ID}"), "name"),
        (lambda d: d.update(notes={"Token": FAKE_SECRET}), "notes.Token"),
    ],
)
def test_embedded_credentials_refused_naming_the_field(mutate, field, tmp_path):
    data = _spec()
    mutate(data)
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(data))
    for source in (path, data):
        with pytest.raises(SpecError) as error:
            load_spec(source)
        message = str(error.value)
        assert f"{field}:" in message and "embeds credentials" in message
        assert FAKE_SECRET not in message and "docs/operations.md" in message


def test_override_cannot_smuggle_a_credential():
    with pytest.raises(SpecError, match=r"output\.url: is a URL with a password"):
        load_spec(_spec(), {"output.url": f"s3://a:{FAKE_SECRET}@bucket/out"})


@pytest.mark.parametrize(("ready", "section"), [("train-tiny-synthetic.yaml", "data"),
                                                 ("pseudolabel-synthetic.yaml", "inputs")])
def test_train_and_pseudolabel_overrides_refused_and_checked_too(ready, section):
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.train import load_train_spec

    load = load_train_spec if ready.startswith("train") else load_pseudolabel_spec
    with pytest.raises(SpecError, match=rf"{section}\.labels: is a URL with a password") as info:
        load(REPO / "jobs" / ready, {f"{section}.labels": f"s3://a:{FAKE_SECRET}@bucket/labels"})
    assert FAKE_SECRET not in str(info.value)
    with pytest.raises(SpecError, match=rf"override '{section}\.shards\.deeper': shards is not a section"):
        load(REPO / "jobs" / ready, {f"{section}.shards.deeper": 1})


def test_evaluate_spec_refuses_too():
    data = {"datasets": [{"name": "d", "outputs": f"gs://u:{FAKE_SECRET}@b/out", "ground_truth": ["gs://b/gt/*.tar"]}],
            "report": {"url": "/tmp/r"}}
    with pytest.raises(SpecError, match=r"datasets\[0\]\.outputs: is a URL with a password"):
        load_evaluate_spec(data)


def test_non_secret_options_and_every_ready_spec_pass():
    ok = {"anon": True, "endpoint_url": "http://127.0.0.1:5000", "token": "anon", "key": "", "region_name": "eu"}
    assert find_embedded_secrets({"output": {"storage_options": ok}, "inputs": {"shards": ["s3://b/x/*.tar"]}}) == []
    assert find_embedded_secrets({"u": "https://host/path?version=3", "v": "s3://bucket/AKIA-not-a-key"}) == []
    ready = sorted((REPO / "jobs").glob("*.yaml"))
    assert ready
    for path in ready:
        assert find_embedded_secrets(yaml.safe_load(path.read_text())) == [], path
