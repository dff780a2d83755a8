"""The reconstruct job spec: validation errors name field and value, ready specs load, the hash."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from jobs.spec import ReconstructJob, SpecError, load_spec, spec_hash

JOBS = Path(__file__).resolve().parents[2] / "jobs"
BASE = {"inputs": {"shards": ["/data/a.tar"]}, "output": {"url": "/tmp/out"}}


def with_(**sections) -> dict:
    d = json.loads(json.dumps(BASE))
    d.update(sections)
    d["model"] = {"allow_random_weights": True, **d.get("model", {})}
    return d


@pytest.mark.parametrize("name", ["ego4d-mp4.yaml", "epic-kitchens-frames.yaml", "rgbd-flow-labels.yaml", "demo.yaml"])
def test_ready_specs_load(name):
    spec = load_spec(JOBS / name)
    assert isinstance(spec, ReconstructJob) and spec.inputs.shards


@pytest.mark.parametrize(
    "sections, needle",
    [
        ({"model": {"preset": "huge"}}, 'model.preset: value "huge"'),
        ({"model": {"presett": "tiny"}}, "model.presett: value \"tiny\": unknown field"),
        ({"resources": {"model_replicas": 0}}, "resources.model_replicas: value 0"),
        ({"windows": {"size": 4, "overlap": 4}}, "overlap=4 must be smaller than size=4"),
        ({"depth": {"source": "provided"}}, "intrinsics.source must be 'supplied'"),
        ({"flow": {"name": "gmflow"}}, "flow.weights"),
        ({"flow": {"name": "none"}}, "flow.name='none' is only allowed"),
        ({"resolution": {"height": "tall"}}, 'resolution.height: value "tall"'),
    ],
)
def test_errors_name_field_and_value(sections, needle):
    with pytest.raises(SpecError) as err:
        load_spec(with_(**sections))
    assert needle in str(err.value)


def test_missing_sections_and_files(tmp_path):
    with pytest.raises(SpecError, match="inputs: value"):
        load_spec({"output": {"url": "/x"}})
    with pytest.raises(SpecError, match="file not found"):
        load_spec(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("inputs: [unclosed")
    with pytest.raises(SpecError, match="not valid YAML"):
        load_spec(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SpecError, match="top level must be a mapping"):
        load_spec(tmp_path / "list.yaml")


def test_yaml_json_and_relative_paths(tmp_path):
    data = {"inputs": {"shards": ["shards/*.tar"]}, "output": {"url": "out"}, "model": {"allow_random_weights": True}}
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(data))
    (tmp_path / "job.json").write_text(json.dumps(data))
    a, b = load_spec(tmp_path / "job.yaml"), load_spec(tmp_path / "job.json")
    assert a == b and a.inputs.shards == [str(tmp_path / "shards/*.tar")] and a.output.url == str(tmp_path / "out")
    over = load_spec(tmp_path / "job.yaml", {"output.url": "s3://b/o", "resources.model_replicas": 3})
    assert over.output.url == "s3://b/o" and over.resources.model_replicas == 3


def test_hash_covers_outputs_not_execution():
    base = spec_hash(load_spec(with_()))
    assert base == spec_hash(load_spec(with_()))
    assert spec_hash(load_spec(with_(resources={"model_replicas": 8}, retries={"max_attempts": 9}))) == base
    assert spec_hash(load_spec(with_(inputs={"shards": ["/other/*.tar"]}, output={"url": "/elsewhere"}))) == base
    assert spec_hash(load_spec(with_(model={"device": "cpu", "batch_windows": 32}))) == base
    assert spec_hash(load_spec(with_(model={"preset": "tiny"}))) != base
    assert spec_hash(load_spec(with_(windows={"size": 5, "overlap": 1}))) != base
    assert spec_hash(load_spec(with_(products={"points": True}))) != base


def test_random_weights_are_a_spec_error_unless_allowed():
    """Old behaviour: the network silently ran with random weights (checkpoint_hash="random-init")."""
    with pytest.raises(SpecError, match=r"model\.checkpoint: the network would run with random weights"):
        load_spec(BASE)
    assert load_spec(with_()).model.allow_random_weights
    assert load_spec(dict(BASE, model={"checkpoint": "/w.ckpt"})).model.checkpoint == "/w.ckpt"
    # the model is not used with provided depth or the stand-in: no checkpoint needed
    load_spec(dict(BASE, depth={"source": "provided"}, intrinsics={"source": "supplied"}))
    load_spec(dict(BASE, model={"name": "stand_in"}))


def test_hash_covers_weight_contents_and_package_version(tmp_path, monkeypatch):
    """Old behaviour: weights were hashed by path (same path, new contents: same hash)."""
    import egomono4d
    from jobs.spec import provenance

    weights = tmp_path / "w.ckpt"
    weights.write_bytes(b"A" * 1000)
    spec = load_spec(dict(BASE, model={"checkpoint": str(weights)}))
    first = spec_hash(spec)
    assert provenance(spec)["weights_sha256"]["model.checkpoint"] == __import__("hashlib").sha256(b"A" * 1000).hexdigest()
    weights.write_bytes(b"B" * 1001)  # same path, new contents (size differs: the cache sees it)
    assert spec_hash(spec) != first
    moved = tmp_path / "moved.ckpt"
    moved.write_bytes(b"B" * 1001)
    assert spec_hash(load_spec(dict(BASE, model={"checkpoint": str(moved)}))) == spec_hash(spec)  # contents, not path
    before = spec_hash(spec)
    monkeypatch.setattr(egomono4d, "__version__", "99.0")
    assert spec_hash(spec) != before
    assert provenance(spec)["package_version"] == "99.0"
    with pytest.raises(SpecError, match=r"model\.checkpoint: value .*: file not found"):
        spec_hash(load_spec(dict(BASE, model={"checkpoint": str(tmp_path / "missing.ckpt")})))


def test_model_replicas_auto_and_retry_backoff_fields():
    spec = load_spec(with_(resources={"model_replicas": "auto", "replica_resources": {"gpu_node": 1}},
                           retries={"backoff_s": 0.5, "clip_attempts": 4}))
    assert spec.resources.model_replicas == "auto" and spec.resources.replica_resources == {"gpu_node": 1}
    assert spec.retries.backoff_s == 0.5 and spec.retries.clip_attempts == 4
    with pytest.raises(SpecError, match=r"resources\.model_replicas"):
        load_spec(with_(resources={"model_replicas": "many"}))


def test_tracks_section_is_the_library_track_config():
    """One config for the tracker (issue 18): the spec's `tracks` section is `egomono4d.correspondence.TrackConfig`
    (its names, defaults and checks; the spec's own default seed_every 8) plus `enabled`; the old keys are
    refused naming the new ones; what the job cannot use (its own flow, CoTracker weights) is refused."""
    from egomono4d.correspondence.tracks import TrackConfig, get_track_provider

    spec = load_spec(with_(tracks={"name": "klt", "grid_size": 7, "klt_window": 15, "fb_threshold": 2.0}))
    assert isinstance(spec.tracks, TrackConfig) and spec.tracks.enabled
    assert spec.tracks.config() == TrackConfig(name="klt", grid_size=7, klt_window=15, fb_threshold=2.0, seed_every=8)
    assert type(get_track_provider(spec.tracks.config())).__name__ == "KLTTracker"
    assert spec_hash(spec) != spec_hash(load_spec(with_(tracks={"name": "klt", "grid_size": 7, "klt_window": 21})))
    for old, new in (("grid", "grid_size"), ("method", "name")):
        with pytest.raises(SpecError, match=f'tracks.{old} is now tracks.{new}.*did you mean "{new}"'):
            load_spec(with_(tracks={old: 7}))
    for tracks, needle in (({"grid_size": 0}, "grid_size"), ({"name": "cotracker"}, "tracks.name"),
                           ({"flow": {"name": "dis", "dis_preset": "fast"}}, "tracks.flow"),
                           ({"weights": "/w.pt"}, "tracks.weights"), ({"grid_sise": 7}, 'did you mean "grid_size"')):
        with pytest.raises(SpecError, match=needle):
            load_spec(with_(tracks=tracks))
