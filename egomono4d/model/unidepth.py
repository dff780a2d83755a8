"""`UniDepth`: the UniDepth V2 (bebc4b2) network — DINOv2 encoder + V2 decoder — used both as
EgoMono4D's backbone and, alone, as the per-frame depth/intrinsics prior (`infer`).

Token budget: EgoMono4D overrides UniDepth's `pixels_bounds` to [900, 1200] patches with
`resolution_level=None` (→ exactly 1200 patches), so a 288×384 frame runs at 420×560
(30×40 patches) inside and outputs are resized back. Parameter names: `pixel_encoder.*`,
`pixel_decoder.*` (under `backbone.unidepth.` in the EgoMono4D state dict).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from math import ceil
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .dinov2 import DinoVisionTransformer, ViTConfig, vit_config
from .unidepth_decoder import DecoderConfig, UniDepthDecoder
from .unidepth_layers import generate_rays, spherical_zbuffer_to_euclidean

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class UniDepthConfig:
    """UniDepth V2 sizes plus the token budget (`pixels_bounds`, in patches)."""

    name: Literal["unidepth_v2"] = "unidepth_v2"
    encoder: ViTConfig = field(default_factory=lambda: vit_config("vits14"))
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    pixels_bounds: tuple[int, int] = (900, 1200)

    @staticmethod
    def from_unidepth_json(
        path_or_dict: str | Path | dict, pixels_bounds: tuple[int, int] = (900, 1200)
    ) -> UniDepthConfig:
        """Config from UniDepth's own JSON (the file beside a UniDepth `.bin`), with EgoMono4D's token budget."""
        if isinstance(path_or_dict, dict):
            raw = path_or_dict
        else:
            try:
                raw = json.loads(Path(path_or_dict).read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise ValueError(f"cannot read UniDepth config {path_or_dict}: {err}") from err
        try:
            model = raw["model"]
            enc = model["pixel_encoder"]
            size = enc["name"].removeprefix("dinov2_")
            if model.get("name", "UniDepthV2") not in ("UniDepthV2", "UniDepthV2old"):
                raise ValueError(f"model.name {model['name']!r} is not UniDepth V2 (bebc4b2)")
            encoder = vit_config(
                size,
                output_idx=list(enc["output_idx"]),
                use_norm=bool(enc.get("use_norm", False)),
                num_register_tokens=int(enc.get("num_register_tokens", 0)),
                interpolate_offset=float(enc.get("interpolate_offset", 0.0)),
            )
            if enc.get("stacking_fn", "last") != "last":
                raise ValueError(f"stacking_fn {enc['stacking_fn']!r} is not supported (only 'last')")
            dec = model["pixel_decoder"]
            decoder = DecoderConfig(
                hidden_dim=int(dec["hidden_dim"]),
                num_heads=int(model["num_heads"]),
                expansion=int(model["expansion"]),
                depths=list(dec["depths"]),
            )
        except (KeyError, TypeError) as err:
            raise ValueError(
                f"UniDepth config {path_or_dict if not isinstance(path_or_dict, dict) else '<dict>'} "
                f"lacks field {err}"
            ) from err
        return UniDepthConfig(encoder=encoder, decoder=decoder, pixels_bounds=tuple(pixels_bounds))


def network_shape(
    height: int, width: int, patch_size: int, pixels_bounds: tuple[int, int]
) -> tuple[tuple[int, int], float]:
    """UniDepth's `_shapes` at max resolution level: network input (h, w) in pixels and the resize ratio.

    With resolution_level None → 10, both bounds become the upper bound: the patch count is
    forced to pixels_bounds[1] at the input's aspect ratio.
    """
    lo, hi = sorted(pixels_bounds)
    target = lo + ceil((hi - lo) * 10 / 10)
    ratio_wh = width / height
    num = max(min((height / patch_size) * (width / patch_size), target), target)
    h = ceil((num / ratio_wh) ** 0.5 - 0.5)
    w = ceil(h * ratio_wh - 0.5)
    return (h * patch_size, w * patch_size), h / height * patch_size


def normalize_imagenet(rgb: Tensor) -> Tensor:
    """(..., 3, H, W) RGB in [0, 1] → ImageNet mean/std normalized."""
    mean = torch.tensor(IMAGENET_MEAN, device=rgb.device, dtype=rgb.dtype)[:, None, None]
    std = torch.tensor(IMAGENET_STD, device=rgb.device, dtype=rgb.dtype)[:, None, None]
    return (rgb - mean) / std


@dataclass
class EncodedTokens:
    """Encoder outputs arranged as the decoder wants them (see `UniDepth.encode`)."""

    features: list[Tensor]  # 4 × (B, h, w, C)
    tokens: list[Tensor]  # 4 × (B, 1, C): cls token of each level's last block
    global_tokens: list[Tensor]  # 2 × (B, 1, C): cls tokens of the last two blocks
    camera_tokens: list[Tensor]  # 4 × (B, 1, C): cls of the last three blocks + tokens[-2]


class UniDepth(nn.Module):
    """UniDepth V2 (bebc4b2). `infer(rgb_uint8)` is the prior; `encode` / `pixel_decoder` serve EgoMono4D."""

    def __init__(self, cfg: UniDepthConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or UniDepthConfig()
        self.pixel_encoder = DinoVisionTransformer(self.cfg.encoder)
        self.pixel_decoder = UniDepthDecoder(
            self.cfg.decoder, self.cfg.encoder.embed_dim, len(self.cfg.encoder.output_idx)
        )

    @property
    def patch_size(self) -> int:
        return self.cfg.encoder.patch_size

    def network_shape(self, height: int, width: int) -> tuple[tuple[int, int], float]:
        return network_shape(height, width, self.patch_size, self.cfg.pixels_bounds)

    def encode(self, rgb_normalized: Tensor) -> EncodedTokens:
        """(B, 3, h, w) normalized network input → per-level features and the token groups."""
        patches, cls_tokens = self.pixel_encoder(rgb_normalized)
        ends = self.cfg.encoder.output_idx
        features = [patches[j - 1].contiguous() for j in ends]
        tokens = [cls_tokens[j - 1].contiguous() for j in ends]
        return EncodedTokens(
            features=features,
            tokens=tokens,
            global_tokens=[cls_tokens[-2], cls_tokens[-1]],
            camera_tokens=[cls_tokens[-3], cls_tokens[-2], cls_tokens[-1], tokens[-2]],
        )

    def to_network_input(self, rgb01: Tensor) -> tuple[Tensor, float]:
        """(B, 3, H, W) RGB in [0, 1] → normalized, resized network input (bilinear, antialias) and ratio."""
        height, width = rgb01.shape[-2:]
        (h, w), ratio = self.network_shape(height, width)
        x = normalize_imagenet(rgb01)
        if (h, w) != (height, width) or ratio != 1.0:
            x = F.interpolate(x, size=(h, w), mode="bilinear", antialias=True)
        return x, ratio

    @torch.no_grad()
    def infer(self, rgb: Tensor, intrinsics: Tensor | None = None) -> dict[str, Tensor]:
        """Per-frame prior. rgb (3, H, W) or (B, 3, H, W): uint8, or float in [0, 1] (or [0, 255]);
        optional pixel K (3, 3) or (B, 3, 3) at H×W, used for the rays instead of the predicted camera.

        Returns depth (B, 1, H, W) z-depth, points (B, 3, H, W) camera-space, intrinsics (B, 3, 3)
        predicted **pixel** K at H×W, confidence (B, 1, H, W).
        """
        if rgb.ndim == 3:
            rgb = rgb.unsqueeze(0)
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (3, H, W) or (B, 3, H, W), got shape {tuple(rgb.shape)}")
        device = next(self.parameters()).device
        rgb = rgb.to(device)
        if rgb.dtype == torch.uint8 or rgb.max() > 5:
            rgb = rgb.float() / 255
        height, width = rgb.shape[-2:]
        x, ratio = self.to_network_input(rgb.float())
        K_net = None
        if intrinsics is not None:
            intrinsics = intrinsics.reshape(-1, 3, 3).to(device).float()
            if intrinsics.shape[0] == 1:
                intrinsics = intrinsics.expand(rgb.shape[0], 3, 3)
            if intrinsics.shape[0] != rgb.shape[0]:
                raise ValueError(f"intrinsics {tuple(intrinsics.shape)} do not match {rgb.shape[0]} images")
            K_net = intrinsics.clone()
            K_net[:, :2] = K_net[:, :2] * ratio  # fx, cx, fy, cy to the network resolution
        enc = self.encode(x)
        outs = self.pixel_decoder(
            enc.features, enc.camera_tokens, enc.global_tokens, tuple(x.shape[-2:]), K_net
        )
        depth = F.interpolate(outs["depth"], size=(height, width), mode="bilinear")
        confidence = F.interpolate(outs["confidence"], size=(height, width), mode="bilinear", antialias=True)
        K = outs["K"].clone()
        K[:, :2] = K[:, :2] / ratio  # back to the input resolution
        angles = generate_rays(intrinsics if intrinsics is not None else K, (height, width))[1]
        angles = angles.transpose(1, 2).reshape(-1, 2, height, width)
        points = spherical_zbuffer_to_euclidean(
            torch.cat((angles, depth), dim=1).permute(0, 2, 3, 1)
        ).permute(0, 3, 1, 2)
        return {"depth": depth, "points": points, "intrinsics": K, "confidence": confidence}
