"""Typed configuration of the EgoMono4D network and its presets.

Presets:
- `vitl14`: the released model (UniDepth V2 ViT-L/14, adapters [256, 256, 384, 384]);
  its state dict has exactly the names/shapes of `state_dict_manifest_vitl14.json`.
- `vits14`: the same architecture on ViT-S/14 (the parity fixtures' configuration).
- `tiny`: a small random-init network of the same architecture (tiny ViT and decoder,
  a smaller token budget) that runs a 4-frame 288×384 window in about a second on CPU;
  for tests of everything downstream. It matches no released weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

from .dinov2 import ViTConfig, vit_config
from .unidepth import UniDepthConfig
from .unidepth_decoder import DecoderConfig
from .video_adapters import VideoAdaptersConfig


@dataclass
class EgoMono4DConfig:
    """The whole network: UniDepth backbone, video adapters, confidence decoder, Procrustes poses.

    weighter_dims: hidden widths of the per-pixel confidence MLP (reference: 512, 64).
    num_points: pixels (torch.linspace indices over H·W) of the Procrustes pose fit (None: all).
    use_correspondence_weights: False gives the pose fit uniform weights (the reference's ablation).
    """

    name: Literal["egomono4d"] = "egomono4d"
    preset: str = "custom"
    unidepth: UniDepthConfig = field(default_factory=UniDepthConfig)
    adapters: VideoAdaptersConfig = field(default_factory=lambda: VideoAdaptersConfig(embed_dim=384))
    weighter_dims: tuple[int, ...] = (512, 64)
    num_points: int | None = 1000
    use_correspondence_weights: bool = True

    def __post_init__(self) -> None:
        if self.adapters.embed_dim != self.unidepth.encoder.embed_dim:
            raise ValueError(
                f"adapters.embed_dim ({self.adapters.embed_dim}) must equal the encoder width "
                f"({self.unidepth.encoder.embed_dim})"
            )
        if len(self.unidepth.encoder.output_idx) != self.adapters.num_levels:
            raise ValueError("encoder output levels and adapters.num_levels differ")
        if self.num_points is not None and self.num_points < 3:
            raise ValueError(f"num_points must be at least 3 (or None), got {self.num_points}")


def _released(size: str) -> EgoMono4DConfig:
    encoder = vit_config(size, use_norm=True)
    return EgoMono4DConfig(
        preset=size,
        unidepth=UniDepthConfig(encoder=encoder, decoder=DecoderConfig()),
        adapters=VideoAdaptersConfig(embed_dim=encoder.embed_dim),
    )


def _tiny() -> EgoMono4DConfig:
    encoder = ViTConfig(embed_dim=64, depth=4, num_heads=2, output_idx=[1, 2, 3, 4], use_norm=True)
    decoder = DecoderConfig(hidden_dim=64, num_heads=4, expansion=2, depths=[1, 0, 0])
    adapters = VideoAdaptersConfig(
        embed_dim=64,
        unet_channels=(32, 32, 48, 48),
        transformer_heads=2,
        transformer_dim_head=16,
        transformer_mlp_dim=64,
    )
    return EgoMono4DConfig(
        preset="tiny",
        unidepth=UniDepthConfig(encoder=encoder, decoder=decoder, pixels_bounds=(192, 192)),
        adapters=adapters,
        weighter_dims=(32, 16),
    )


PRESETS = {"vits14": lambda: _released("vits14"), "vitl14": lambda: _released("vitl14"), "tiny": _tiny}


def get_config(preset_or_config: str | EgoMono4DConfig) -> EgoMono4DConfig:
    """The config of a preset name (`tiny`, `vits14`, `vitl14`) or a given config (returned as a copy)."""
    if isinstance(preset_or_config, EgoMono4DConfig):
        return replace(preset_or_config)
    if isinstance(preset_or_config, str):
        if preset_or_config not in PRESETS:
            raise ValueError(f"unknown model preset {preset_or_config!r}; expected one of {sorted(PRESETS)}")
        return PRESETS[preset_or_config]()
    raise TypeError(f"expected a preset name or an EgoMono4DConfig, got {type(preset_or_config).__name__}")


def config_to_dict(cfg: EgoMono4DConfig) -> dict:
    """JSON-ready dict of a config (nested dataclasses as dicts)."""
    return asdict(cfg)


def config_from_dict(raw: dict) -> EgoMono4DConfig:
    """Inverse of `config_to_dict`; raises ValueError naming the bad field."""
    try:
        uni = dict(raw["unidepth"])
        encoder = ViTConfig(**uni["encoder"])
        decoder = DecoderConfig(**uni["decoder"])
        unidepth = UniDepthConfig(
            name=uni.get("name", "unidepth_v2"),
            encoder=encoder,
            decoder=decoder,
            pixels_bounds=tuple(uni["pixels_bounds"]),
        )
        adapters_raw = dict(raw["adapters"])
        adapters_raw["unet_channels"] = tuple(adapters_raw["unet_channels"])
        adapters = VideoAdaptersConfig(**adapters_raw)
        rest = {k: raw[k] for k in ("name", "preset", "num_points", "use_correspondence_weights") if k in raw}
        return EgoMono4DConfig(
            unidepth=unidepth, adapters=adapters, weighter_dims=tuple(raw["weighter_dims"]), **rest
        )
    except (KeyError, TypeError) as err:
        raise ValueError(f"invalid EgoMono4D config: {err}") from err
