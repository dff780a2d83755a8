"""Issue 20 items 3 and 6: one path rule for every path field of every spec kind (inside a spec file: against
the spec's folder; on the command line: against the current directory), and spec errors that help
("did you mean", the command for another kind, no pydantic `<root>: value {...}: Value error,` prefix)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from jobs.pseudolabel import load_pseudolabel_spec
from jobs.spec import PATH_FIELDS, SpecError, load_spec
from jobs.train import load_train_spec


def _get(spec, dotted: str):
    node = spec
    for part in dotted.split("."):
        node = getattr(node, part)
    return node


def _set(data: dict, dotted: str, value) -> None:
    *parents, leaf = dotted.split(".")
    for p in parents:
        data = data.setdefault(p, {})
    data[leaf] = value


BASE = {
    "reconstruct": {"inputs": {"shards": ["x.tar"]}, "output": {"url": "o"}, "model": {"allow_random_weights": True}},
    "pseudolabel": {"kind": "pseudolabel", "inputs": {"shards": ["x.tar"]}, "output": {"url": "o"}},
    "train": {"kind": "train", "data": {"shards": ["x.tar"], "labels": "l"}, "model": {"init": "random"},
              "checkpoints": {"storage": "c"}},
}
LOADERS = {"reconstruct": load_spec, "pseudolabel": load_pseudolabel_spec, "train": load_train_spec}
# the loaders' other checks want some fields set together; the path values themselves are what is tested
EXTRA = {("train", "data.val_shards"): {"data.val_labels": "vl"}, ("train", "model.weights"): {"model.init": "checkpoint"},
         ("train", "model.unidepth_config"): {"model.init": "unidepth", "model.weights": "w.bin"},
         ("pseudolabel", "prior.weights"): {"prior.source": "unidepth", "prior.config": "u.json"},
         ("pseudolabel", "prior.config"): {"prior.source": "unidepth", "prior.weights": "u.bin"}}
CASES = [(kind, f) for kind, fields in PATH_FIELDS.items() for f in fields]


def _value(field: str, rel: str):
    return [rel] if field in ("inputs.shards", "data.shards", "data.val_shards") else rel


def _first(value):
    return value[0] if isinstance(value, list) else value


@pytest.mark.parametrize("kind, field", CASES, ids=[f"{k}:{f}" for k, f in CASES])
def test_every_path_field_resolves_against_the_spec_folder_and_flags_against_the_cwd(kind, field, tmp_path, monkeypatch):
    folder = tmp_path / "specs"
    folder.mkdir()
    data = yaml.safe_load(yaml.safe_dump(BASE[kind]))
    for k, v in EXTRA.get((kind, field), {}).items():
        _set(data, k, v)
    _set(data, field, _value(field, "rel/thing"))
    path = folder / "job.yaml"
    path.write_text(yaml.safe_dump(data))
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    spec = LOADERS[kind](str(path))
    assert _first(_get(spec, field)) == str(folder / "rel" / "thing")  # inside the file: the spec's folder
    spec = LOADERS[kind](str(path), {field: _value(field, "flag/thing")})
    assert _first(_get(spec, field)) == str(elsewhere / "flag" / "thing")  # on the command line: the cwd
    spec = LOADERS[kind](str(path), {field: _value(field, "s3://bucket/thing")})
    assert _first(_get(spec, field)) == "s3://bucket/thing"  # URLs untouched


def test_model_checkpoint_no_longer_resolves_against_the_cwd(tmp_path, monkeypatch):
    """Before: only inputs.shards and output.url followed the spec's folder; model.checkpoint the cwd."""
    (tmp_path / "jobs").mkdir()
    path = tmp_path / "jobs" / "job.yaml"
    path.write_text(yaml.safe_dump({"inputs": {"shards": ["s.tar"]}, "output": {"url": "out"},
                                    "model": {"checkpoint": "weights/model.safetensors"},
                                    "flow": {"name": "gmflow", "weights": "weights/gmflow.pth"}}))
    monkeypatch.chdir(tmp_path)
    spec = load_spec(str(path))
    assert spec.model.checkpoint == str(tmp_path / "jobs/weights/model.safetensors")
    assert spec.flow.weights == str(tmp_path / "jobs/weights/gmflow.pth")


def test_cli_output_flag_resolves_against_the_cwd(tmp_path, monkeypatch):
    """Before: `run jobs/x.yaml --output out/x` wrote into jobs/out/x."""
    from service.cli.cmd_run import parse_overrides

    (tmp_path / "jobs").mkdir()
    path = tmp_path / "jobs" / "job.yaml"
    path.write_text(yaml.safe_dump(BASE["reconstruct"]))
    monkeypatch.chdir(tmp_path)
    overrides = parse_overrides([]) | {"output.url": "out/x"}
    assert load_spec(str(path), overrides).output.url == str(tmp_path / "out/x")


@pytest.mark.parametrize("section, typo, fix", [("model", "checkpont", "checkpoint"), ("depth.fit", "stepz", "steps"),
                                                ("resources", "model_replica", "model_replicas")])
def test_a_typod_field_says_did_you_mean_the_same_way_everywhere(section, typo, fix):
    data = yaml.safe_load(yaml.safe_dump(BASE["reconstruct"]))
    _set(data, f"{section}.{typo}", 1)
    with pytest.raises(SpecError) as info:
        load_spec(data)
    assert f'{section}.{typo}: value 1: unknown field (not allowed) (did you mean "{fix}"?)' in str(info.value)
    assert "Unexpected keyword argument" not in str(info.value)  # the dataclass section (depth.fit) says the same


def test_a_typod_literal_and_kind_say_did_you_mean():
    with pytest.raises(SpecError, match=r'model.name: value "egomono4": .* \(did you mean "egomono4d"\?\)'):
        load_spec({**BASE["reconstruct"], "model": {"name": "egomono4"}})
    with pytest.raises(SpecError, match=r'kind: value "reconstuct": unknown kind \(did you mean "reconstruct"\?\)'):
        load_spec({**BASE["reconstruct"], "kind": "reconstuct"})


@pytest.mark.parametrize("kind, loader, command", [("train", load_spec, "egomono4d train"),
                                                   ("reconstruct", load_train_spec, "egomono4d run"),
                                                   ("pseudolabel", load_spec, "egomono4d pseudolabel")])
def test_a_spec_of_another_kind_names_its_command(kind, loader, command, tmp_path):
    """Before: `run` on a train spec printed 9 field errors."""
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({**BASE["train"], "kind": kind}))
    with pytest.raises(SpecError) as info:
        loader(str(path))
    assert f"is a `kind: {kind}` spec — use `{command} SPEC`" in str(info.value)
    assert "\n" not in str(info.value)


def test_whole_spec_checks_have_no_pydantic_root_prefix():
    with pytest.raises(SpecError) as info:
        load_spec({"inputs": {"shards": ["x.tar"]}, "output": {"url": "o"}})
    text = str(info.value)
    assert "model.checkpoint: the network would run with random weights" in text
    assert "<root>" not in text and "Value error," not in text


def test_the_ready_job_files_still_load():
    for path in sorted(Path("jobs").glob("*.yaml")):
        kind = yaml.safe_load(path.read_text()).get("kind", "reconstruct")
        if kind in LOADERS:  # (files whose weights the demo supplies: random weights allowed here)
            LOADERS[kind](str(path), {"model.allow_random_weights": True} if kind == "reconstruct" else None)
