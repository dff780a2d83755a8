"""The reconstruct job spec (pydantic v2): the single source of truth for a run.

Load with `load_spec(path_or_dict)`; every error names the field and the value. The spec's
hash (`spec_hash(spec)`) covers only the sections that change the outputs (model, depth,
intrinsics, flow, tracks, windows, resolution, products, limits) — not inputs, output,
resources or retries, so a rerun with more replicas or more shards continues the same output.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from egomono4d.correspondence.flow import FlowConfig
from egomono4d.correspondence.tracks import TrackConfig
from egomono4d.fitting.config import FitConfig
from egomono4d.reconstruction.refine import RefineConfig
from jobs.errors import SpecError
from jobs.secrets import refuse_embedded_secrets


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class InputsSpec(_Section):
    """Input clip shards: fsspec URLs, globs (`/data/*.tar`) or brace ranges (`train-{000000..000099}.tar`).
    Relative local paths are resolved against the spec file's folder."""

    shards: list[str] = Field(min_length=1)


class OutputSpec(_Section):
    """Output root (local path or fsspec URL). `on_spec_change`: a rerun with a different spec hash
    either refuses (default) or writes into `<url>/v-<spec hash>`."""

    url: str = Field(min_length=1)
    on_spec_change: Literal["refuse", "new_version"] = "refuse"


class ModelSpec(_Section):
    """The depth/pose predictor used when `depth.source == "model"`.

    name: "egomono4d" (the network, `egomono4d.model.build_model(preset)`) or "stand_in"
          (a fixed-latency predictor that uses no CPU: planes at 1 m, identity poses; for
          pipeline tests and benchmarks only).
    preset: network size; checkpoint: path/URL of weights. Without a checkpoint the network would run
          with random weights: that is a spec error unless `allow_random_weights: true` (tests and
          benchmarks), and such outputs record `checkpoint_hash="random-init"`.
    device: "auto" picks cuda when the replica has a GPU; dtype: inference dtype.
    stand_in_latency_s: the stand-in's latency per window (seconds).
    batch_windows: windows per forward pass, gathered from several clips.
    """

    name: Literal["egomono4d", "stand_in"] = "egomono4d"
    preset: Literal["tiny", "vits14", "vitl14"] = "vitl14"
    checkpoint: str | None = None
    allow_random_weights: bool = False
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "float16", "bfloat16"] = "float32"
    stand_in_latency_s: float = Field(default=0.1, ge=0.0, le=60.0)
    batch_windows: int = Field(default=4, ge=1, le=256)


class DepthSpec(_Section):
    """`model`: depth and poses from the network (up to scale). `provided`: RGB-D clips; poses and
    3D flow from each clip's own `{key}.depth.npy` (metric) — clips without depth fail.
    `fit` (EXPERIMENTAL): no weights needed — each clip is fitted to its own optical flow and tracks
    (FlowMap-style gradient descent, `egomono4d.fitting`, up to scale), settings in `fit`
    (`egomono4d.fitting.FitConfig`: steps, init random|checkpoint, ...); see docs/fitting.md."""

    source: Literal["model", "provided", "fit"] = "model"
    fit: FitConfig = Field(default_factory=FitConfig)


class IntrinsicsSpec(_Section):
    """`predicted` by the model, or `supplied` from the clip metadata (clips without them fail)."""

    source: Literal["predicted", "supplied"] = "predicted"


class FlowSpec(_Section):
    """Optical flow provider (`egomono4d.correspondence.FlowConfig`); `none` only with the stand-in model.
    gmflow: `weights` (a GMFlow file), else the GMFlow inside the job's `model.checkpoint` (a released
    EgoMono4D checkpoint); one of the two is required (`check_flow`)."""

    name: Literal["dis", "gmflow", "none"] = "dis"
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    weights: str | None = None
    device: Literal["cpu", "cuda"] = "cpu"

    def config(self, num_threads: int | None = 1):
        """The library's `FlowConfig` of this section (the one conversion; `none` has none)."""
        from egomono4d.correspondence.flow import FlowConfig

        if self.name == "none":
            raise ValueError("flow.name='none': no flow provider")
        return FlowConfig(name=self.name, dis_preset=self.dis_preset, weights=self.weights, device=self.device,
                          num_threads=num_threads)


def check_flow(flow: FlowSpec, checkpoint: str | None) -> None:
    """The flow checks every job kind shares (raises ValueError naming the field): GMFlow needs
    `flow.weights` or a `model.checkpoint` that holds GMFlow."""
    if flow.name == "gmflow" and not flow.weights and not checkpoint:
        raise ValueError(
            "flow.weights: GMFlow needs a weights file, or model.checkpoint set to a released checkpoint "
            "that holds GMFlow (flow_predictor.model.*) (flow.name='gmflow', weights=None)"
        )


# The keys of the spec's old tracks section (before it became the library's TrackConfig): a job file that still
# uses one is refused naming the new key.
RENAMED_TRACK_FIELDS = {"method": "name", "grid": "grid_size"}


@pydantic_dataclass(config=ConfigDict(extra="forbid"))
class TracksSpec(TrackConfig):
    """3D flow labels: the library's `egomono4d.correspondence.TrackConfig` IS this section (its fields, names and
    checks), plus `enabled`. 2D tracks on a `grid_size × grid_size` lattice queried at `query_frame`, lifted to 3D.

    name: `flow_chain` (chains the job's dense flow, the `flow` section) or `klt` (pyramidal Lucas–Kanade;
    `klt_window`, `klt_levels`). seed_every: every K frames, new queries in the grid cells no visible track
    covers (tracks that cover the whole clip); null: one query frame only. fb_threshold, appearance_threshold,
    appearance_reference: when a track is lost (`TrackConfig`). The job's trackers use the job's flow, so
    `tracks.flow` stays unset; CoTracker is not part of this build.
    """

    name: Literal["flow_chain", "klt"] = "flow_chain"
    seed_every: int | None = Field(default=8, ge=1)
    enabled: bool = True

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for old, new in RENAMED_TRACK_FIELDS.items():
                if old in data:
                    raise ValueError(f'tracks.{old} is now tracks.{new} (the library TrackConfig\'s name): did you mean "{new}"?')
        return data

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.flow != FlowConfig():
            raise ValueError("tracks.flow: the job's trackers chain the job's own flow (the `flow` section); "
                             "leave tracks.flow unset")
        if self.weights is not None:
            raise ValueError("tracks.weights: only a CoTracker needs weights, and CoTracker is not part of this build")

    def config(self) -> TrackConfig:
        """This section as the plain library `TrackConfig` (without `enabled`): what `get_track_provider` takes."""
        return TrackConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TrackConfig)})


class WindowSpec(_Section):
    """Sliding windows: `size` frames (N_w) overlapping by `overlap` (N_o)."""

    size: int = Field(default=4, ge=2, le=64)
    overlap: int = Field(default=1, ge=1)

    @model_validator(mode="after")
    def _check(self) -> WindowSpec:
        if self.overlap >= self.size:
            raise ValueError(f"overlap={self.overlap} must be smaller than size={self.size}")
        return self


class ResolutionSpec(_Section):
    """Model resolution. `resize`: `crop` scales to cover then centre-crops (the reference's
    300×400 → 288×384), `stretch` resizes to exactly H×W, `none` keeps the input size
    (must already be height×width)."""

    height: int = Field(default=288, ge=16, le=4096)
    width: int = Field(default=384, ge=16, le=4096)
    resize: Literal["crop", "stretch", "none"] = "crop"


class ProductsSpec(_Section):
    """What to store: frames (always), world `points` (float16, large), `tracks3d`, flying-pixel threshold."""

    points: bool = False
    tracks3d: bool = True
    flying_threshold: float = Field(default=0.03, gt=0.0)


class ResourcesSpec(_Section):
    """Ray resources per stage.

    model_replicas: long-lived inference actors: a number, or `auto` = as many as the cluster's nodes
          can hold (replicas follow the cluster: more start when nodes with their resources join).
          gpus_per_replica / cpus_per_replica / replica_resources (custom Ray resources, e.g. a node
          label resource of the GPU group) are each replica's resources.
    cpus_per_decode / cpus_per_correspond / cpus_per_finish: CPU per task of each CPU stage.
    gpus_per_correspond: with `flow.device: cuda`, correspondence runs on the model replica (which
          holds the GPU) unless this declares a GPU fraction for separate correspondence tasks
          (then `--dry-run` checks that fraction still fits beside the replicas).
    max_replicas_auto: the cap of `model_replicas: auto`.
    max_shards_in_flight / max_clips_in_flight: bounded queues (backpressure; memory flat).
    recycle_replica_after_clips: replace a replica after this many clips (GPU memory leaks).
    replicas_per_feeder: hierarchical dispatch: a job with more replicas than this runs one feeder (a
          scheduler loop with its own replicas and committers, `service.runtime.feeder`) per this many
          replicas, and the driver only lists and hands out shards; up to it, one driver loop feeds all.
    """

    model_replicas: int | Literal["auto"] = Field(default=1, union_mode="left_to_right")
    max_replicas_auto: int = Field(default=1024, ge=1, le=4096)
    gpus_per_replica: float = Field(default=0.0, ge=0.0)
    cpus_per_replica: float = Field(default=1.0, ge=0.0)
    replica_resources: dict[str, float] = Field(default_factory=dict)
    gpus_per_correspond: float | None = Field(default=None, gt=0.0, le=1.0)
    cpus_per_decode: float = Field(default=1.0, gt=0.0)
    cpus_per_correspond: float = Field(default=1.0, gt=0.0)
    cpus_per_finish: float = Field(default=1.0, gt=0.0)
    max_shards_in_flight: int = Field(default=2, ge=1)
    max_clips_in_flight: int = Field(default=8, ge=1)
    recycle_replica_after_clips: int = Field(default=1000, ge=1)
    replicas_per_feeder: int = Field(default=64, ge=1, le=4096)

    @field_validator("model_replicas", mode="before")
    @classmethod
    def _replicas(cls, v):
        if v == "auto":
            return v
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 4096:
            raise ValueError("must be an integer in [1, 4096] or 'auto'")
        return v


class RetriesSpec(_Section):
    """Retries with exponential backoff and jitter (delay of retry n: min(backoff_max_s, backoff_s * 2^(n-1)),
    the last `jitter` share of it random).

    max_attempts: attempts of a shard whose own machinery fails (listing, committer, commit) before it
    is quarantined; clips finished in an earlier attempt are not recomputed.
    clip_attempts: attempts of one clip after transient errors (a lost replica or worker) before that
    clip alone fails with the reason. Bad input is never retried: the clip fails at once.
    stall_s: seconds without any progress before the job stops and names what cannot be scheduled."""

    max_attempts: int = Field(default=3, ge=1, le=100)
    clip_attempts: int = Field(default=3, ge=1, le=100)
    backoff_s: float = Field(default=1.0, ge=0.0, le=3600.0)
    backoff_max_s: float = Field(default=60.0, ge=0.0, le=3600.0)
    jitter: float = Field(default=0.5, ge=0.0, le=1.0)
    stall_s: float = Field(default=300.0, gt=0.0)


class LimitsSpec(_Section):
    """Per-clip sanity limits (`egomono4d.io.ClipLimits`, same names and defaults): frames, sides, bytes
    per member, decoded bytes of a clip (checked from headers before decoding), decompressed `.npz`
    bytes, members per shard, fps range, focal length / max(H, W) range, and the memory a clip's stages
    may hold (`egomono4d.io.clip.clip_memory_bytes(T, H, W)` at the model's resolution, also checked
    before decoding)."""

    min_frames: int = Field(default=2, ge=1)
    max_frames: int = Field(default=4096, ge=2)
    min_side: int = Field(default=16, ge=1)
    max_side: int = Field(default=4096, ge=16)
    max_member_bytes: int = Field(default=512 * 1024 * 1024, ge=1024)
    max_decoded_bytes: int = Field(default=2 * 1024**3, ge=1024)
    max_npz_bytes: int = Field(default=1024**3, ge=1024)
    max_members_per_shard: int = Field(default=1_000_000, ge=1)
    min_fps: float = Field(default=0.01, gt=0.0)
    max_fps: float = Field(default=10000.0, gt=0.0)
    min_focal_ratio: float = Field(default=0.05, gt=0.0)
    max_focal_ratio: float = Field(default=100.0, gt=0.0)
    max_clip_memory_bytes: int = Field(default=16 * 1024**3, ge=1024)


class ReconstructJob(_Section):
    """A reconstruct job: inputs → outputs with every setting that matters."""

    kind: Literal["reconstruct"] = "reconstruct"
    version: Literal[1] = 1
    name: str = "reconstruct"
    inputs: InputsSpec
    output: OutputSpec
    model: ModelSpec = ModelSpec()
    depth: DepthSpec = DepthSpec()
    intrinsics: IntrinsicsSpec = IntrinsicsSpec()
    flow: FlowSpec = FlowSpec()
    tracks: TracksSpec = Field(default_factory=TracksSpec)
    refine: RefineConfig = RefineConfig()
    windows: WindowSpec = WindowSpec()
    resolution: ResolutionSpec = ResolutionSpec()
    products: ProductsSpec = ProductsSpec()
    resources: ResourcesSpec = ResourcesSpec()
    retries: RetriesSpec = RetriesSpec()
    limits: LimitsSpec = LimitsSpec()

    @model_validator(mode="after")
    def _check(self) -> ReconstructJob:
        if self.flow.name == "none":
            if self.depth.source == "provided" or self.model.name != "stand_in":
                raise ValueError("flow.name='none' is only allowed with model.name='stand_in' and depth.source='model'")
            if self.tracks.enabled:
                raise ValueError("tracks.enabled=True needs a flow provider (flow.name='none' given)")
        if (self.model.name == "egomono4d" and self.depth.source == "model" and not self.model.checkpoint
                and not self.model.allow_random_weights):
            raise ValueError(
                "model.checkpoint: the network would run with random weights (model.name='egomono4d', "
                "checkpoint=None); set model.checkpoint, or model.allow_random_weights: true for tests/benchmarks"
            )
        check_flow(self.flow, self.model.checkpoint)
        if self.depth.source == "fit" and self.depth.fit.init == "checkpoint" and not self.model.checkpoint:
            raise ValueError(
                "depth.fit.init='checkpoint' (test-time refinement) needs model.checkpoint (the network to refine)"
            )
        if self.depth.source == "provided" and self.intrinsics.source != "supplied":
            raise ValueError(
                "intrinsics.source must be 'supplied' with depth.source='provided' (metric depth needs the real camera)"
            )
        return self

    @property
    def depth_units(self) -> str:
        return "metric" if self.depth.source == "provided" else "up_to_scale"


HASHED_SECTIONS = ("kind", "version", "model", "depth", "intrinsics", "flow", "tracks", "refine", "windows", "resolution",
                   "products", "limits")
EXECUTION_ONLY_MODEL_FIELDS = ("device", "batch_windows", "allow_random_weights")
# spec fields that name weight files: the hash covers the files' contents (SHA-256), not their paths
WEIGHT_FIELDS = (("model", "checkpoint"), ("flow", "weights"))


def hashed_content(spec: ReconstructJob) -> dict:
    """The part of the spec that determines the outputs (what the hash covers)."""
    data = spec.model_dump(mode="json")
    content = {k: data[k] for k in HASHED_SECTIONS}
    content["model"] = {k: v for k, v in content["model"].items() if k not in EXECUTION_ONLY_MODEL_FIELDS}
    return without_weight_paths(content, WEIGHT_FIELDS)


def without_weight_paths(content: dict, fields: tuple[tuple[str, str], ...]) -> dict:
    """`content` (a spec dump) with each named weight file (`fields`: (section, field)) replaced by
    "<sha256>": a weight file counts by its contents (`provenance`), not by its path."""
    for section, name in fields:
        if isinstance(content.get(section), dict) and content[section].get(name):
            content[section] = dict(content[section], **{name: "<sha256>"})
    return content


def content_hash(content: dict) -> str:
    """SHA-256 (hex, 16 chars) of a JSON-able dict, key order independent: the spec hashes of every kind."""
    blob = json.dumps(content, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def weight_digests(spec: BaseModel, fields: tuple[tuple[str, str], ...] = WEIGHT_FIELDS) -> dict[str, str]:
    """{"model.checkpoint": sha256 hex, ...} of the weight files the spec names (`fields`, default
    `WEIGHT_FIELDS`); each file is hashed once per (path, size, mtime) (`weights_sha256`)."""
    out = {}
    for section, name in fields:
        url = getattr(getattr(spec, section, None), name, None)
        if url:
            try:
                out[f"{section}.{name}"] = weights_sha256(url)
            except FileNotFoundError as exc:
                raise SpecError(f"{section}.{name}: value {url!r}: file not found") from exc
    return out


_DIGESTS: dict[tuple, str] = {}


def weights_sha256(url: str) -> str:
    """SHA-256 (hex) of a weight file's contents, cached by (url, size, mtime/ETag)."""
    import fsspec

    fs, path = fsspec.core.url_to_fs(url)
    info = fs.info(path)
    key = (url, info.get("size"), info.get("mtime") or info.get("LastModified") or info.get("ETag"))
    if key not in _DIGESTS:
        h = hashlib.sha256()
        with fs.open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def package_version() -> str:
    import egomono4d

    return str(getattr(egomono4d, "__version__", "unknown"))


def provenance(spec: BaseModel, fields: tuple[tuple[str, str], ...] = WEIGHT_FIELDS) -> dict:
    """What produced an output beyond the spec text: weight-file digests (of `fields`) and the package
    version (recorded in job.json and every manifest, and covered by the spec hash)."""
    return {"weights_sha256": weight_digests(spec, fields), "package_version": package_version()}


def spec_hash(spec: ReconstructJob) -> str:
    """SHA-256 (hex, 16 chars) of the output-determining part of the spec, the weight files'
    contents and the package version (`provenance`)."""
    return content_hash(dict(hashed_content(spec), provenance=provenance(spec)))


def _fields_at(model: Any, loc: tuple) -> list[str]:
    """The field names of the section at `loc` (a pydantic model or dataclass, walked from `model`)."""
    import dataclasses
    import typing

    def section(tp: Any) -> Any:
        for arg in (typing.get_args(tp) or ()):
            found = section(arg)
            if found is not None:
                return found
        return tp if (isinstance(tp, type) and (issubclass(tp, BaseModel) or dataclasses.is_dataclass(tp))) else None

    node = model
    for part in loc:
        if node is None:
            return []
        if isinstance(part, int):
            continue
        if isinstance(node, type) and issubclass(node, BaseModel):
            info = node.model_fields.get(str(part))
            node = section(info.annotation) if info is not None else None
        elif dataclasses.is_dataclass(node):
            hints = typing.get_type_hints(node)
            node = section(hints.get(str(part)))
        else:
            return []
    if isinstance(node, type) and issubclass(node, BaseModel):
        return list(node.model_fields)
    if node is not None and dataclasses.is_dataclass(node):
        return [f.name for f in dataclasses.fields(node)]
    return []


def did_you_mean(word: str, choices: list[str]) -> str:
    """' (did you mean "x"?)' for the closest of `choices` to a typo'd `word`, else ''."""
    import difflib

    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f' (did you mean "{close[0]}"?)' if close else ""


def format_validation_error(exc: ValidationError, model: Any = None) -> str:
    """`invalid job spec:` then one `field: value: problem` line per error. With `model` (the spec's
    class), an unknown field names the closest known one ("did you mean ..."). A whole-spec check
    (no field) is its own message, without pydantic's `<root>: value {...}: Value error,` prefix."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        value = err.get("input")
        shown = json.dumps(value, default=str) if not isinstance(value, dict) else "{...}"
        if len(shown) > 120:
            shown = shown[:117] + "..."
        msg = err["msg"]
        if err["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
            known = _fields_at(model, tuple(err["loc"][:-1])) if model is not None else []
            msg = "unknown field (not allowed)" + did_you_mean(str(err["loc"][-1]), known)
        elif err["type"] == "literal_error" and isinstance(value, str):
            expected = str((err.get("ctx") or {}).get("expected", ""))
            msg += did_you_mean(value, [c.strip(" '\"") for c in expected.replace(" or ", ",").split(",")])
        if err["type"] == "value_error" and msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
            if not err["loc"]:  # a check of the whole spec: its message names its fields
                lines.append(msg)
                continue
        lines.append(f"{loc}: value {shown}: {msg}")
    return "invalid job spec:\n  " + "\n  ".join(lines)


# The command that runs each spec kind (a spec given to another command is refused naming this one).
KIND_COMMANDS = {"reconstruct": "egomono4d run", "pseudolabel": "egomono4d pseudolabel",
                 "train": "egomono4d train", "evaluate": "egomono4d eval"}

# THE PATH RULE (docs/job-spec.md "Paths"): every local path inside a spec file resolves against the
# spec file's folder; every path given on the command line (`--output`, a `--set` of a path field)
# against the current directory. URLs (`s3://...`) and absolute paths are left as they are. These are
# the path fields of each kind (dotted; a list value is resolved item by item).
PATH_FIELDS: dict[str, tuple[str, ...]] = {
    "reconstruct": ("inputs.shards", "output.url", "model.checkpoint", "flow.weights"),
    "pseudolabel": ("inputs.shards", "output.url", "model.checkpoint", "flow.weights", "prior.weights",
                    "prior.config"),
    "train": ("data.shards", "data.val_shards", "data.labels", "data.val_labels", "model.weights",
              "model.unidepth_config", "checkpoints.storage"),
}


def resolve_path(url: Any, base: Path) -> Any:
    """A relative local path resolved against `base`; URLs, absolute paths and non-strings unchanged."""
    if not isinstance(url, str) or not url or "://" in url or url.startswith(("/", "{")):
        return url
    return str((base / url).resolve())


def resolve_spec_paths(data: dict, base: Path, fields: tuple[str, ...]) -> dict:
    """`data` (a raw spec mapping, not changed) with every path field in `fields` resolved against `base`."""
    data = dict(data)
    for dotted in fields:
        *parents, leaf = dotted.split(".")
        node = data
        for p in parents:
            if not isinstance(node.get(p), dict):
                node = None
                break
            node[p] = dict(node[p])
            node = node[p]
        if node is not None and leaf in node:
            v = node[leaf]
            node[leaf] = [resolve_path(x, base) for x in v] if isinstance(v, list) else resolve_path(v, base)
    return data


def resolve_override_paths(overrides: dict[str, Any] | None, fields: tuple[str, ...]) -> dict[str, Any]:
    """Command-line overrides with their path fields resolved against the current directory."""
    cwd = Path.cwd()
    out = {}
    for key, v in (overrides or {}).items():
        if key in fields:
            v = [resolve_path(x, cwd) for x in v] if isinstance(v, list) else resolve_path(v, cwd)
        out[key] = v
    return out


def check_kind(data: dict, expected: str, where: str) -> None:
    """Refuse a spec of another kind naming the command that runs it, and a typo'd kind with the closest."""
    kind = data.get("kind", expected)
    if kind == expected:
        return
    if kind in KIND_COMMANDS:
        raise SpecError(f"{where} is a `kind: {kind}` spec — use `{KIND_COMMANDS[kind]} SPEC` "
                        f"(`{KIND_COMMANDS[expected]}` runs `kind: {expected}` specs)")
    raise SpecError(f"{where}: kind: value {json.dumps(kind, default=str)}: unknown kind"
                    f"{did_you_mean(str(kind), list(KIND_COMMANDS))}; one of {', '.join(KIND_COMMANDS)}")


def load_raw_spec(source: str | Path | dict[str, Any], overrides: dict[str, Any] | None, kind: str,
                  what: str) -> dict[str, Any]:
    """The raw mapping of a `kind` spec with THE PATH RULE applied: file paths against the spec's folder,
    command-line overrides (applied after) against the current directory; another kind is refused."""
    data, base = read_spec_source(source, what)
    where = f"{what} {str(source)!r}" if not isinstance(source, dict) else what
    check_kind(data, kind, where)
    fields = PATH_FIELDS.get(kind, ())
    data = resolve_spec_paths(data, base, fields)
    apply_overrides(data, resolve_override_paths(overrides, fields), what)
    return data


def _resolve_relative(data: dict, base: Path) -> dict:
    """Resolve relative local input/output paths against `base` (THE PATH RULE, `resolve_spec_paths`)."""
    return resolve_spec_paths(data, base, ("inputs.shards", "output.url"))


def read_spec_source(source: str | Path | dict[str, Any], what: str) -> tuple[dict[str, Any], Path]:
    """The raw mapping of a spec (YAML/JSON file or dict) and the folder its relative paths are
    resolved against (the file's folder; the working directory for a dict). `what` names the
    kind of spec in errors ("job spec", "evaluate spec")."""
    if isinstance(source, dict):
        refuse_embedded_secrets(source, what)  # jobs/secrets.py: credentials never come from a spec
        return dict(source), Path.cwd()
    path = Path(source)
    if not path.is_file():
        raise SpecError(f"{what} {str(path)!r}: file not found")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        kind = "JSON" if path.suffix == ".json" else "YAML"
        raise SpecError(f"{what} {str(path)!r}: not valid {kind}: {exc}") from exc
    if not isinstance(data, dict):
        raise SpecError(f"{what} {str(path)!r}: top level must be a mapping, got {type(data).__name__}")
    refuse_embedded_secrets(data, f"{what} {str(path)!r}")
    return data, path.resolve().parent


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any] | None, what: str) -> None:
    """Set dotted keys (`{"output.url": "/tmp/out"}`) in a raw spec mapping, in place, then refuse the
    result if the overrides embedded a credential (`jobs/secrets.py`). `what` names the spec kind in errors."""
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SpecError(f"override {dotted!r}: {p} is not a section")
        node[leaf] = value
    if overrides:
        refuse_embedded_secrets(data, f"{what} (with --set overrides)")


def load_spec(source: str | Path | dict[str, Any], overrides: dict[str, Any] | None = None) -> ReconstructJob:
    """Load and validate a spec from a YAML/JSON file or a dict; raise `SpecError` naming field and value.

    overrides: dotted keys to set before validation, e.g. {"output.url": "/tmp/out"}.
    """
    data = load_raw_spec(source, overrides, "reconstruct", "job spec")
    try:
        return ReconstructJob.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_validation_error(exc, ReconstructJob)) from exc


def spec_json_schema() -> dict:
    """JSON schema of the spec (for docs generation)."""
    return ReconstructJob.model_json_schema()
