"""Golden outputs (issue 18, Done when): a fixed reconstruct job (RGB-D synthetic shard: provided depth, supplied K,
DIS flow, re-seeded flow-chain tracks, refinement on, points on), a fixed pseudo-label job and 3 training steps give
today the outputs recorded from the base commit 8ad2807 (`tests/golden/fixtures`, made by `record.py`): every
committed Parquet table column by column (pyarrow equality; NaN equals NaN), every label array, every weight
tensor (sha256) and every step loss / validation metric.

A change of outputs that is meant is written HERE, by name, with its reason — never tolerated silently:

    ADDED_COLUMNS    {(table, column): reason}  a column added after the fixture: not in the fixture, skipped
    CONVERTED        {(table, column): (function, reason)}  a changed layout: the function turns the fixture's
                     column into today's layout before the comparison
    SPEC_HASH_CHANGES  [(new hash, reason)]  a change of the spec hash (a new hashed field): the newest is expected
    TOLERANT         {(table, column): reason}  removing a round trip changed float rounding: equal within
                     1e-6 relative (REL) instead of exactly
    TOLERANT_LABELS / TOLERANT_WEIGHTS / TOLERANT_TRAIN  the same for label arrays, weight tensors, train scalars
    RERECORDED_TRAIN  [(commit, reason)]  train.json re-recorded (`record.py`'s train part) for a meant change that
                     three Adam steps amplify beyond any tolerance; the base record stays (train-8ad2807.json) and
                     the first step's losses (before any update) must still equal it within REL

Run-dependent values (clock, temporary paths) are removed on both sides by `golden_jobs.normalize`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from egomono4d.io.annotation import ANNOTATION_COLUMNS
from tests.golden import golden_jobs

pytestmark = [pytest.mark.ray, pytest.mark.slow]

FIXTURES = Path(__file__).parent / "fixtures"
REL = 1e-6

ADDED_COLUMNS: dict[tuple[str, str], str] = {
    **{("clips", name): "issue 21: the clip's dataset annotation (schema 1.4), null for the golden job's "
       "unannotated synthetic clips" for name, _ in ANNOTATION_COLUMNS},
    ("tracks3d", "length"): "issue 19 (S): schema 1.5 stores each track over its span only (start_frame + length); "
    "the frames in the span (CONVERTED: the lists)",
}
# The golden reconstruct spec's hash (`jobs.spec.spec_hash`), recorded at 8ad2807, then changed on purpose by
# (new hash, reason), newest last: `clips.spec_hash` and every table's `egomono4d.spec_hash` must be the newest.
SPEC_HASH_CHANGES: list[tuple[str, str]] = [
    ("3246efc660f6894a", "issue 23 (P, 33a6436): FitConfig gained hashed fields with their defaults (edge-aware "
     "prior, gap flow pairs, coarse-to-fine grids, IRLS); the golden job does not fit, nothing else moved"),
    ("ab237907b8ab5833", "issue 19 (T): RefineConfig gained hashed fields (match_level, match_min_height, "
     "reuse_flows, frame_pose_min_px); the refined poses moved on purpose (MOVED)"),
    ("a5a35944b603593c", "issue 23 (P, 55060c8; lead, d24cc84): FitConfig gained gap_points_per_pair (hashed with "
     "its default); track_weight went to 0 and back to 100; the golden job does not fit, nothing else moved"),
    ("820ab21112aaad65", "issue 19 (T): RefineConfig.match_min_height default 64 -> 32 (96x128 clips match at "
     "pyramid level 1); the golden clips (48x64) still match at level 0: nothing moved by it (the refinement's "
     "cost changes are named in MOVED)"),
    ("42c387b826f7f9c0", "issue 18 (V): the spec's tracks section is the library TrackConfig (method -> name, grid "
     "-> grid_size; TrackConfig's other fields hashed with their defaults: the same tracker); with issue 19's (T) "
     "limits.max_clip_memory_bytes (hashed with its default); nothing else moved"),
    ("6327c08cce4d8e32", "issue 23 (P): FitConfig gained the triangulation-restart fields (triangulate_at/_gap/"
     "_every/_focal/_prior/_sigma_px, refine_learning_rate; off, hashed with their defaults); the golden job does "
     "not fit, nothing else moved"),
    ("d7173ec002f56d34", "issue 19 (lead): RefineConfig gained deviation_per_drift (the deviation bound follows the "
     "chain's measured drift; hashed with its default); the golden clips' refinements were kept before and are "
     "kept now: nothing moved by it (refine_json's new chain_drift key is named in MOVED_JSON_KEYS)"),
    ("22a01f6483576ccb", "issue 23 (lead, 22 December): FitConfig gained the bundle stage's fields (bundle_steps "
     "0: off, bundle_depth_levels, bundle_learning_rate; hashed with their defaults); the golden job does not fit, "
     "nothing else moved"),
    ("1335b6f75fe68720", "issue 23 (lead, 22 December, fifth session): FitConfig gained bundle_track_weight (None: "
     "track_weight; hashed with its default); the golden job does not fit, nothing else moved"),
    ("e412811cbc58e128", "issue 23 (lead, 22 December, fifth session): FitConfig's defaults changed (steps 300 -> "
     "150, track2d_weight 1 -> 3, bundle_steps 0 -> 100, irls off -> on; hashed with their defaults); the golden job "
     "does not fit, nothing else moved"),
]


def _spec_hash_today(column):
    import pyarrow as pa

    return pa.chunked_array([pa.array([SPEC_HASH_CHANGES[-1][0]] * len(column), pa.string())])


def _span_lists(width: int):
    """The fixture's dense per-track lists (num_frames entries of `width` values, NaN / False where unseen) cut to
    each track's span, its first to its last seen frame (schema 1.5; the track's own NaNs / visible flags)."""

    def convert(column):
        import pyarrow as pa

        rows = []
        for values in column.to_pylist():
            dense = np.asarray(values, np.float32 if width == 3 else bool).reshape(-1, width)
            seen = np.flatnonzero(np.isfinite(dense).all(1) if width == 3 else dense[:, 0])
            kept = dense[seen[0] : seen[-1] + 1] if seen.size else dense[:0]
            rows.append(kept.reshape(-1).tolist())
        return pa.chunked_array([pa.array(rows, column.type)])

    return convert


_SPANS = ("issue 19 (S): schema 1.5 stores each 3D track over its span only (first to last visible frame; "
          "start_frame + length), not num_frames positions with NaN where unseen")
CONVERTED: dict[tuple[str, str], tuple[object, str]] = {
    ("clips", "spec_hash"): (_spec_hash_today, "the spec hash moves with SPEC_HASH_CHANGES (named there)"),
    ("tracks3d", "xyz_world"): (_span_lists(3), _SPANS),
    ("tracks3d", "xyz_camera0"): (_span_lists(3), _SPANS),
    ("tracks3d", "visible"): (_span_lists(1), _SPANS),
}
TOLERANT: dict[tuple[str, str], str] = {}
# values changed on purpose after the fixture: {(table, column): (largest |change| allowed, reason)} for float
# columns (same type, list lengths and nulls), {(table, column): (JSON keys allowed to change, reason)} for JSON
_ISSUE19 = ("issue 19 (T): the refinement's frame poses reuse the correspondence stage's flows next to a keyframe "
            "and are measured only for windows whose chained poses disagree with the graph by >= 0.5 px "
            "(RefineConfig.frame_pose_min_px); keyframe poses unchanged; the golden clips' ATE against the renderer "
            "went 4.04e-4 -> 3.86e-4 and 4.38e-4 -> 3.79e-4 of the extent (accuracy: "
            "tests/egomono4d/reconstruction/test_refine_resolution.py)")
_ISSUE19_COST = ("issue 19 (T): the refinement's cost — overlap edges fitted on a stride grid of <= 4096 pixels per "
                 "shared frame, keyframe/frame matches on <= 2048 stride-grid pixels (was 4096), chained poses composed "
                 "in float64 (not via float32 extrinsics): the solved graph moves by < 1 mm; the golden clips' ATE "
                 "against the renderer 3.86e-4 / 3.79e-4 -> 3.66e-4 / 4.16e-4 of the extent (fixture 4.04e-4 / "
                 "4.38e-4); the 24-frame bench clips' ATE held or improved (docs/conventions.md, clip refinement)")
_ISSUE19_MATCH = ("issue 19 (T, 3rd change): keyframe/frame matches on <= 512 stride-grid pixels (was 2048), overlap "
                  "edges on <= 1024 per shared frame (was 4096), each frame between keyframes matched to the nearer "
                  "keyframe only (was both around it), Lucas-Kanade without its coarser pyramid level; the 24/400-frame "
                  "bench clips' ATE stays within the issue's "
                  "bounds (docs/conventions.md, clip refinement)")
_ISSUE19_DRIFT = ("issue 19 (lead): refine_json gains `chain_drift`, the chain's drift its own keyframe/loop/track "
                  "edges measure, which the deviation bound now admits (a new key; no recorded value moved by it)")
MOVED: dict[tuple[str, str], tuple[float, str]] = {
    # against the fixture after the 3rd change: extrinsics 3.1e-3, points 5.9e-3, tracks 4.2e-3, sim3 1.1e-3,
    # residual 1.8e-4 measured (T)
    ("frames", "extrinsics"): (0.01, _ISSUE19 + "; " + _ISSUE19_MATCH),  # metres / rotation entries: 3.4e-3 measured
    ("tracks3d", "xyz_world"): (0.01, _ISSUE19 + "; " + _ISSUE19_MATCH),  # metres: 3.5e-3 measured (the tracks follow the poses)
    ("tracks3d", "xyz_camera0"): (0.01, _ISSUE19 + "; " + _ISSUE19_MATCH),
    # metres: 3.9e-3 measured (B): the world points are the same depths moved by the moved poses
    ("frames", "points"): (0.01, _ISSUE19 + "; " + _ISSUE19_MATCH),
    # metres / matrix entries: 7.2e-4 (sim3), 4.1e-4 (residual) measured (T, 2nd issue-19 change)
    ("clips", "window_sim3"): (0.01, _ISSUE19_COST + "; " + _ISSUE19_MATCH),
    ("clips", "window_residual"): (0.01, _ISSUE19_COST + "; " + _ISSUE19_MATCH),
}
MOVED_JSON_KEYS: dict[tuple[str, str], tuple[tuple[str, ...], str]] = {
    ("clips", "refine_json"): (("frame_posed_frames", "deviation", "residual_before", "residual_after", "cost_before",
                                "cost_after", "chain_drift"),
                               _ISSUE19 + "; " + _ISSUE19_COST + "; " + _ISSUE19_MATCH + "; " + _ISSUE19_DRIFT),  # 8 -> 3 frames posed per clip
}
TOLERANT_LABELS: dict[str, str] = {}  # "<clip key>/<field>" -> reason
TOLERANT_WEIGHTS: dict[str, str] = {}  # state-dict name prefix -> reason (compared by sum and projections)
TOLERANT_TRAIN: dict[str, str] = {  # "losses" / "validation" -> reason
    "validation": "issue 18 (B): the held-out ground truth keeps its pixel K (float64, `GroundTruth`) and the metric "
    "takes its normalized view by division, instead of a float32 copy normalized by x (1/W) at load: chamfer_mm "
    "moved by 8e-9 relative (the losses and every other metric are bitwise equal)",
}
RERECORDED_TRAIN: list[tuple[str, str]] = [
    ("a154234", "issue 23 (lead, 22 December, sixth session): egomono4d.losses.tracking_3d_loss sums over the usable "
     "(s, t, track) terms only, in another order: the first step's losses moved by <= 1.2e-7 relative "
     "(loss_tracking_3d 1.9262017 -> 1.9262019), and after three Adam steps some weights by more (a near-zero "
     "weight sum by 0.48 relative, the validation's loss_flow_3d by 2.2e-4): re-recorded from this code"),
]
# schema-metadata keys whose value may change on purpose, with the reason
CHANGED_METADATA: dict[tuple[str, str], str] = {
    **{(table, "egomono4d.schema_version"): "issue 21: 1.3 -> 1.4, the clips annotation columns; issue 19 (S): "
       "1.4 -> 1.5, tracks3d over the tracks' spans" for table in ("frames", "tracks3d", "clips")},
    **{(table, "egomono4d.conventions"): "issue 19 (S): the tracks convention says the lists hold the span only"
       for table in ("frames", "tracks3d", "clips")},
}


def _values(column) -> tuple[np.ndarray, np.ndarray]:
    """(flat values as float64, list offsets / validity signature) of a numeric column or a (nested) list of
    numbers, for a NaN-aware comparison."""
    import pyarrow as pa

    arr = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    shape = [np.asarray(arr.is_valid()).astype(np.int64)]
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        if not pa.types.is_fixed_size_list(arr.type):
            shape.append(np.asarray(arr.offsets))
        arr = arr.flatten()
    return np.asarray(arr.to_numpy(zero_copy_only=False), np.float64), np.concatenate(shape)


def _without_keys(column, keys: tuple[str, ...]):
    """A JSON string column with `keys` removed from each object."""
    import pyarrow as pa

    values = [None if v is None else json.dumps({k: x for k, x in json.loads(v).items() if k not in keys})
              for v in column.to_pylist()]
    return pa.chunked_array([pa.array(values, pa.string())])


# binary columns holding float16 maps (docs/formats.md conventions), decoded for a MOVED comparison
FLOAT16_BYTES = {("frames", "depth"), ("frames", "points")}


def _float16_values(column) -> tuple[np.ndarray, np.ndarray]:
    """(every float16 value of a bytes column as float64, per-row byte lengths + validity)."""
    rows = column.to_pylist()
    values = [np.frombuffer(r, np.float16) for r in rows if r is not None]
    lengths = np.asarray([-1 if r is None else len(r) for r in rows], np.int64)
    return (np.concatenate(values).astype(np.float64) if values else np.zeros(0)), lengths


def _same_column(table: str, name: str, recorded, current) -> None:
    import pyarrow as pa

    where = f"{table}.{name}"
    if recorded.equals(current):
        return
    assert recorded.type == current.type, f"{where}: type {current.type}, recorded {recorded.type}"
    base = recorded.type
    while pa.types.is_list(base) or pa.types.is_fixed_size_list(base) or pa.types.is_large_list(base):
        base = base.value_type
    if (table, name) in FLOAT16_BYTES and (table, name) in MOVED:  # float16 maps stored as bytes: decoded
        (a, sa), (b, sb) = (_float16_values(c) for c in (recorded, current))
    else:
        assert pa.types.is_floating(base), f"{where}: values differ from the recorded ones"
        (a, sa), (b, sb) = _values(recorded), _values(current)
    assert np.array_equal(sa, sb), f"{where}: list lengths / nulls differ from the recorded ones"
    if (table, name) in TOLERANT:
        np.testing.assert_allclose(b, a, rtol=REL, atol=0, equal_nan=True, err_msg=where)
    elif (table, name) in MOVED:
        bound = MOVED[(table, name)][0]
        assert np.array_equal(np.isnan(a), np.isnan(b)), f"{where}: NaNs moved"
        assert np.nanmax(np.abs(a - b), initial=0.0) <= bound, (
            f"{where}: max |diff| {np.nanmax(np.abs(a - b)):.3g} > the {bound} named in MOVED")
    else:
        assert np.array_equal(a, b, equal_nan=True), (
            f"{where}: max |diff| {np.nanmax(np.abs(a - b)):.3g} (not exact; name it in TOLERANT with the reason)")


@pytest.fixture(scope="module")
def outputs(ray_cluster, tmp_path_factory):
    work = tmp_path_factory.mktemp("golden")
    tables = golden_jobs.reconstruct_job(work)
    labels = golden_jobs.pseudolabel_job(work)
    return tables, labels, golden_jobs.train_steps(work)


def test_reconstruct_tables_equal_the_recorded(outputs):
    import pyarrow.parquet as pq

    tables, _, _ = outputs
    recorded = {p.stem: pq.read_table(p) for p in sorted((FIXTURES / "reconstruct").glob("*.parquet"))}
    assert sorted(tables) == sorted(recorded), "committed tables differ from the recorded ones"
    problems: list[str] = []
    for name, want in recorded.items():
        got = tables[name]
        added = [c for c in got.column_names if (name, c) in ADDED_COLUMNS]
        assert [c for c in got.column_names if c not in added] == want.column_names, (
            f"{name}: columns {got.column_names}, recorded {want.column_names} (name added ones in ADDED_COLUMNS)")
        assert got.num_rows == want.num_rows, f"{name}: {got.num_rows} rows, recorded {want.num_rows}"
        for column in want.column_names:  # every column checked; all differences reported together
            expected = want.column(column)
            if (name, column) in CONVERTED:
                expected = CONVERTED[(name, column)][0](expected)
            current = got.column(column)
            if (name, column) in MOVED_JSON_KEYS:
                expected, current = (_without_keys(c, MOVED_JSON_KEYS[(name, column)][0]) for c in (expected, current))
            try:
                _same_column(name, column, expected, current)
            except AssertionError as error:
                problems.append(str(error).splitlines()[0])
        meta_want, meta_got = want.schema.metadata or {}, got.schema.metadata or {}
        if SPEC_HASH_CHANGES and b"egomono4d.spec_hash" in meta_want:
            meta_want = {**meta_want, b"egomono4d.spec_hash": SPEC_HASH_CHANGES[-1][0].encode()}
        for key in sorted(set(meta_want) | set(meta_got)):
            if (name, key.decode()) not in CHANGED_METADATA and meta_got.get(key) != meta_want.get(key):
                problems.append(f"{name}: schema metadata {key.decode()} changed")
    assert not problems, "\n".join(problems)


def test_pseudolabel_arrays_equal_the_recorded(outputs):
    _, labels, _ = outputs
    with np.load(FIXTURES / "labels.npz") as z:
        recorded = {k: z[k] for k in z.files}
    assert sorted(labels) == sorted(recorded)
    for key, want in recorded.items():
        got = labels[key]
        assert got.dtype == want.dtype and got.shape == want.shape, (key, got.dtype, got.shape, want.dtype, want.shape)
        if key in TOLERANT_LABELS:
            np.testing.assert_allclose(got, want, rtol=REL, atol=0, err_msg=key)
        else:
            assert np.array_equal(got, want, equal_nan=True), f"{key}: differs from the recorded labels"


def test_first_training_step_losses_equal_the_base_record(outputs):
    """The losses of the first step (before any update) against the base commit's record (train-8ad2807.json):
    what a re-recording (RERECORDED_TRAIN) may not hide — every loss within REL relative."""
    _, _, train = outputs
    base = json.loads((FIXTURES / "train-8ad2807.json").read_text())
    assert sorted(train["losses"][0]) == sorted(base["losses"][0])
    for name, want in base["losses"][0].items():
        assert train["losses"][0][name] == pytest.approx(want, rel=REL), name


def test_three_training_steps_give_the_recorded_weights(outputs):
    _, _, train = outputs
    recorded = json.loads((FIXTURES / "train.json").read_text())
    assert sorted(train["weights"]) == sorted(recorded["weights"])
    for name, want in recorded["weights"].items():
        got = train["weights"][name]
        assert (got["shape"], got["dtype"]) == (want["shape"], want["dtype"]), name
        if any(name.startswith(p) for p in TOLERANT_WEIGHTS):
            np.testing.assert_allclose([got["sum"], got["abs_sum"], *got["projection"]],
                                       [want["sum"], want["abs_sum"], *want["projection"]], rtol=REL, err_msg=name)
        else:
            assert got["sha256"] == want["sha256"], f"{name}: weights differ from the recorded ones"
    for part in ("losses", "validation"):
        if part in TOLERANT_TRAIN:
            flat = lambda v: np.asarray([x for d in (v if isinstance(v, list) else [v]) for x in d.values()])
            np.testing.assert_allclose(flat(train[part]), flat(recorded[part]), rtol=REL, err_msg=part)
        else:
            assert train[part] == recorded[part], f"{part} differ from the recorded ones"
