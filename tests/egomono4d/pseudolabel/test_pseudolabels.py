"""Pseudo-labels: priors, non-flying / static masks, the monocular-like degradation, side-car shards."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest

from egomono4d.correspondence.masks import epipolar_dynamic_masks
from egomono4d.pseudolabel import (
    LabelShardWriter,
    LabelStore,
    PseudoLabels,
    degrade_depth,
    make_labels,
    read_labels,
)
from egomono4d.pseudolabel.priors import PriorError, ProvidedPrior
from egomono4d.pseudolabel.sidecar import LabelFormatError


@pytest.fixture(scope="module")
def clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    return render_clip(SceneConfig(num_frames=5, height=48, width=64, track_grid=4, body_size=0.15), 3)


@pytest.fixture(scope="module")
def flows(clip):
    from egomono4d.correspondence.flow import FlowConfig, get_flow_provider

    return get_flow_provider(FlowConfig(name="dis", num_threads=1)).compute(clip.frames)


def test_provided_prior_normalizes_the_clip_intrinsics(clip):
    depth, K = ProvidedPrior().predict(clip.frames, clip.depth, clip.intrinsics, key="k")
    h, w = clip.frames.shape[1:3]
    fx, fy, cx, cy = (float(clip.intrinsics[0, 0]), float(clip.intrinsics[1, 1]), float(clip.intrinsics[0, 2]),
                      float(clip.intrinsics[1, 2]))  # fmt: skip
    expected = np.array([[fx / w, 0, cx / w], [0, fy / h, cy / h], [0, 0, 1]])
    assert K.shape == (5, 3, 3) and np.allclose(K, expected, atol=1e-6)
    assert np.array_equal(depth, clip.depth)


def test_provided_prior_without_depth_or_intrinsics_fails_with_the_clip_named(clip):
    with pytest.raises(PriorError, match=r"k7.*depth\.npy"):
        ProvidedPrior().predict(clip.frames, None, clip.intrinsics, key="k7")
    with pytest.raises(PriorError, match="no intrinsics"):
        ProvidedPrior().predict(clip.frames, clip.depth, None, key="k7")


def test_non_flying_is_the_reference_np_gradient_rule(clip, flows):
    depth = clip.depth.astype(np.float32)
    labels = make_labels(clip.frames, depth, np.tile(np.eye(3), (5, 1, 1)), flows, flying_threshold=0.05)
    for t in range(5):
        gy, gx = np.gradient(depth[t].astype(np.float64))
        flying = np.sqrt(gx**2 + gy**2) > 0.05
        assert np.array_equal(labels.non_flying[t], ~flying)
    assert 0.0 < labels.non_flying.mean() < 1.0
    assert labels.prior_depth.dtype == np.float16


def test_static_masks_epipolar_and_supplied_rules(clip, flows):
    depth, K = ProvidedPrior().predict(clip.frames, clip.depth, clip.intrinsics)
    plain = make_labels(clip.frames, depth, K, flows)
    epi = epipolar_dynamic_masks(flows)
    assert np.array_equal(plain.static, ~epi.dynamic)
    supplied = np.zeros_like(clip.dynamic_mask)
    supplied[1] = clip.dynamic_mask[1]
    supplied[1, :4, :4] = True  # frame 1 has a supplied mask, the others none
    prefer = make_labels(clip.frames, depth, K, flows, supplied, supplied="prefer")
    assert np.array_equal(prefer.static[1], ~supplied[1])  # the supplied mask wins where it marks pixels
    assert np.array_equal(prefer.static[0], ~epi.dynamic[0])  # elsewhere the epipolar mask
    union = make_labels(clip.frames, depth, K, flows, supplied, supplied="union")
    assert np.array_equal(union.static, ~(epi.dynamic | supplied))
    ignore = make_labels(clip.frames, depth, K, flows, supplied, supplied="ignore")
    assert np.array_equal(ignore.static, plain.static)


def test_degrade_depth_is_a_per_frame_scale_times_a_bounded_smooth_distortion(clip):
    depth = clip.depth.astype(np.float32)
    a = degrade_depth(depth, seed=5)
    assert np.array_equal(a, degrade_depth(depth, seed=5)) and not np.array_equal(a, degrade_depth(depth, seed=6))
    ratio = a / depth
    rng = np.random.default_rng(5)
    scales = np.exp(rng.normal(0.0, 0.15, size=depth.shape[0]))  # the documented draw order: scales first
    for t in range(depth.shape[0]):
        g = ratio[t] / scales[t] - 1.0
        assert np.abs(g).max() <= 0.12 + 1e-5
        assert np.abs(np.diff(g, axis=1)).max() < 0.02  # smooth: tiny change between neighbouring pixels
    assert np.std([np.median(ratio[t]) for t in range(depth.shape[0])]) > 0.01  # the scale differs per frame


def _labels(t=3, h=8, w=10, seed=0) -> PseudoLabels:
    rng = np.random.default_rng(seed)
    return PseudoLabels(
        prior_depth=rng.uniform(0.5, 3, (t, h, w)).astype(np.float16),
        prior_intrinsics=np.tile(np.array([[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]], np.float32), (t, 1, 1)),
        non_flying=rng.random((t, h, w)) > 0.2,
        static=rng.random((t, h, w)) > 0.3,
        info={"height": h, "width": w, "num_frames": t},
    )


def test_sidecar_round_trip_read_with_a_plain_tar_reader(tmp_path):
    root = str(tmp_path / "labels")
    writer = LabelShardWriter(root, "s0-abc", spec_hash="h", input_url="/in/s0.tar")
    a, b = _labels(seed=1), _labels(seed=2)
    writer.add("clip-a", a)
    writer.add("clip-b", b)
    writer.add_failure("clip-c", "decode: broken")
    with pytest.raises(LabelFormatError, match="not committed"):
        read_labels(root, "s0-abc")  # nothing visible before the manifest
    manifest = writer.commit()
    assert manifest["clips_ok"] == ["clip-a", "clip-b"] and manifest["clips_failed"] == {"clip-c": "decode: broken"}
    with tarfile.open(tmp_path / "labels/labels/s0-abc.tar") as tar:  # an independent reader: tarfile + np.load
        names = tar.getnames()
        depth = np.load(io.BytesIO(tar.extractfile("clip-b.prior_depth.npy").read()))
        static = np.load(io.BytesIO(tar.extractfile("clip-b.static.npy").read()))
        info = json.loads(tar.extractfile("clip-a.labels.json").read())
    assert set(names) == {f"clip-{k}.{m}" for k in "ab" for m in
                          ("prior_depth.npy", "prior_intrinsics.npy", "non_flying.npy", "static.npy", "labels.json")}
    assert depth.dtype == np.float16 and np.array_equal(depth, b.prior_depth) and np.array_equal(static, b.static)
    assert info == a.info
    store = LabelStore(root)
    got = store.get("clip-a")
    assert np.array_equal(got.non_flying, a.non_flying) and np.allclose(got.prior_intrinsics, a.prior_intrinsics)
    assert "clip-c" not in store and store.failed == {"clip-c": "decode: broken"}
    with pytest.raises(KeyError, match="labelling failed: decode: broken"):
        store.get("clip-c")


def test_aborted_attempt_leaves_nothing_and_store_of_empty_root_says_what_to_do(tmp_path):
    root = str(tmp_path / "labels")
    writer = LabelShardWriter(root, "s1", spec_hash="h")
    writer.add("x", _labels())
    writer.abort()
    assert not (tmp_path / "labels/labels").exists() and list((tmp_path / "labels/_staging").iterdir()) == []
    with pytest.raises(LabelFormatError, match="run a `kind: pseudolabel` job"):
        LabelStore(root)


def test_malformed_label_sample_is_named(tmp_path):
    root = tmp_path / "labels"
    writer = LabelShardWriter(str(root), "s2", spec_hash="h")
    bad = _labels()
    bad.static = bad.static[:, :4]
    with pytest.raises(ValueError, match="static has shape"):
        bad.validate("k")
    writer.add("k", _labels())
    writer.commit()
    tar_path = root / "labels/s2.tar"
    data = tar_path.read_bytes()
    tar_path.write_bytes(data[: len(data) // 3])  # truncated
    with pytest.raises(LabelFormatError, match=r"s2\.tar"):
        read_labels(str(root), "s2")


def test_store_skips_a_corrupt_manifest_and_names_it(tmp_path):
    """A corrupt manifest (empty, e.g. a crash mid-write on a filesystem without atomic rename) hides only its
    own shard; the store reads the others and names the bad file (old behaviour: json.loads crashed the reader)."""
    root = tmp_path / "labels"
    writer = LabelShardWriter(str(root), "s3", spec_hash="h")
    writer.add("k", _labels())
    writer.commit()
    (root / "manifests/s4.json").write_text("")
    store = LabelStore(str(root))
    assert "k" in store and list(store.shard_of) == ["k"]
    assert len(store.problems) == 1 and "s4.json" in store.problems[0] and "empty" in store.problems[0]
