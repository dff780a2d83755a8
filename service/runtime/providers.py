"""The correspondence providers every job kind shares, built once per process (a replica, a prepare worker) and
cached by their settings: `flow_provider(flow, checkpoint)` (the spec's `flow` section: DIS, or GMFlow from
`flow.weights` / a released checkpoint) and `track_provider(config)` (a `TrackConfig`). Reconstruct's correspond
stage and the pseudo-label kind's prepare both use them; nothing kind-specific lives here."""

from __future__ import annotations

from egomono4d.correspondence import FlowProvider, TrackConfig
from egomono4d.correspondence.flow import GMFlowProvider, get_flow_provider
from egomono4d.correspondence.tracks import TrackProvider, get_track_provider

_PROVIDERS: dict = {}


def flow_provider(flow, checkpoint: str | None) -> FlowProvider:
    """The one flow builder of every job kind (cached per process): `flow` is a `jobs.spec.FlowSpec`;
    GMFlow from `flow.weights`, else the GMFlow inside `checkpoint` (a released EgoMono4D checkpoint)."""
    key = ("flow", flow.model_dump_json(), checkpoint)
    if key not in _PROVIDERS:
        cfg = flow.config(num_threads=1)
        if cfg.name == "gmflow":  # flow.weights, else the released checkpoint's GMFlow (logged: which one)
            from egomono4d.model.loading import load_gmflow  # start-up cost: the network, GMFlow only

            _PROVIDERS[key] = GMFlowProvider(cfg, model=load_gmflow(flow.weights, checkpoint)[0])
        else:
            _PROVIDERS[key] = get_flow_provider(cfg)
    return _PROVIDERS[key]


def track_provider(config: TrackConfig) -> TrackProvider:
    """The 2D tracker of `config` (cached per process, keyed by its settings)."""
    key = ("tracks", repr(config))
    if key not in _PROVIDERS:
        _PROVIDERS[key] = get_track_provider(config)
    return _PROVIDERS[key]
