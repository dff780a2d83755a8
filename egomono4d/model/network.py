"""`EgoMono4D`: the whole network of the reference's default inference configuration.

Per window of F ≥ 2 frames (B windows at once), as the reference `nvds_unidepth` backbone +
`model` intrinsics + `procrustes_flow` extrinsics:
1. ImageNet-normalize, resize to the UniDepth token budget (288×384 → 420×560), DINOv2 encoder.
2. Video adapters (UNet3D per level, temporal transformers; `video_adapters.py`).
3. UniDepth decoder → depth, confidence, per-pixel latents, pixel K; resized back to H×W.
4. Confidence masks of each pair (t, t+1) from depth latents, projected adapter features and
   UniDepth confidence (frame t sampled at xy + backward flow).
5. Window-averaged **normalized** intrinsics (or the caller's), camera-space surfaces, and
   camera-to-world poses chained from weighted Procrustes fits on `num_points` linspace pixels.

State-dict names are the reference's (`backbone.unidepth.*`, `backbone.feature_fusion_unet_list.*`,
`backbone.token_projector_list.*`, `backbone.global_token_projector_list.*`,
`backbone.camera_token_projector_list.*`, `backbone.dino_projector.*`,
`backbone.corr_weighter_perpoint.*`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry import normalize_intrinsics, unproject
from .confidence import correspondence_weights, make_correspondence_weighter, make_dino_projector
from .config import EgoMono4DConfig, get_config
from .output import WindowOutput
from .pose_head import procrustes_poses
from .unidepth import UniDepth
from .video_adapters import VideoAdapters


class NvdsUniDepthBackbone(VideoAdapters):
    """The reference `backbone`: UniDepth + video adapters (inherited lists) + confidence-decoder layers."""

    def __init__(self, cfg: EgoMono4DConfig) -> None:
        super().__init__(cfg.adapters)
        hidden = cfg.unidepth.decoder.hidden_dim
        self.unidepth = UniDepth(cfg.unidepth)
        self.dino_projector = make_dino_projector(
            cfg.unidepth.encoder.embed_dim * cfg.adapters.num_levels, hidden
        )
        self.corr_weighter_perpoint = make_correspondence_weighter(hidden, tuple(cfg.weighter_dims))


class EgoMono4D(nn.Module):
    """EgoMono4D network; `forward_window` maps a window of frames + flows to a `WindowOutput`."""

    def __init__(self, cfg: EgoMono4DConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = NvdsUniDepthBackbone(cfg)
        #: frames per checkpointed decoder chunk when training (memory; see `_decode`); None = off
        self.decoder_checkpoint_frames: int | None = 2

    @staticmethod
    def _check_inputs(
        videos: Tensor, flows_forward: Tensor, flows_backward: Tensor
    ) -> tuple[int, int, int, int]:
        if videos.ndim != 5 or videos.shape[2] != 3:
            raise ValueError(f"videos must be (B, F, 3, H, W), got {tuple(videos.shape)}")
        b, f, _, h, w = videos.shape
        if f < 2:
            raise ValueError(f"videos must have at least 2 frames per window, got F={f}")
        for name, flow in (("flows_forward", flows_forward), ("flows_backward", flows_backward)):
            if tuple(flow.shape) != (b, f - 1, h, w, 2):
                raise ValueError(
                    f"{name} must be (B, F-1, H, W, 2) = {(b, f - 1, h, w, 2)}, got {tuple(flow.shape)}"
                )
        for name, value in (
            ("videos", videos),
            ("flows_forward", flows_forward),
            ("flows_backward", flows_backward),
        ):
            if not torch.isfinite(value).all():
                raise ValueError(f"{name} contains NaN or infinite values")
        vmin, vmax = float(videos.min()), float(videos.max())
        if vmin < 0.0 or vmax > 1.0:
            raise ValueError(f"videos must be RGB in [0, 1], got values in [{vmin:.3g}, {vmax:.3g}]")
        return b, f, h, w

    @staticmethod
    def _supplied_intrinsics(intrinsics_pixels: Tensor, b: int, f: int, height: int, width: int) -> Tensor:
        """The supplied pixel K (B, 3, 3) or (B, F, 3, 3) at H×W → normalized K (B, F, 3, 3) float32
        (`egomono4d.geometry.normalize_intrinsics`, in the input's precision)."""
        if intrinsics_pixels.shape[-2:] != (3, 3) or intrinsics_pixels.ndim not in (3, 4):
            raise ValueError(
                f"intrinsics_pixels must be pixel K (B, 3, 3) or (B, F, 3, 3), got {tuple(intrinsics_pixels.shape)}"
            )
        if intrinsics_pixels.ndim == 3:
            intrinsics_pixels = intrinsics_pixels[:, None].expand(-1, f, -1, -1)
        if tuple(intrinsics_pixels.shape[:2]) != (b, f):
            raise ValueError(
                f"intrinsics_pixels batch/frames {tuple(intrinsics_pixels.shape[:2])} do not match the videos' {(b, f)}"
            )
        if (
            not torch.isfinite(intrinsics_pixels).all()
            or (intrinsics_pixels[..., 0, 0] <= 0).any()
            or (intrinsics_pixels[..., 1, 1] <= 0).any()
        ):
            raise ValueError("intrinsics_pixels must be finite with positive focal lengths")
        return normalize_intrinsics(intrinsics_pixels, height, width).to(torch.float32)

    def forward_window(
        self,
        videos: Tensor,
        flows_forward: Tensor,
        flows_backward: Tensor,
        intrinsics_pixels: Tensor | None = None,
    ) -> WindowOutput:
        """videos (B, F, 3, H, W) RGB in [0, 1]; flows (B, F-1, H, W, 2) **normalized** (pixels / (W, H)).

        intrinsics_pixels: optional **pixel** K (B, 3, 3) or (B, F, 3, 3) at the videos' H×W — the clip's
        supplied camera, the extra every `WindowPredictor` reads under this one name — used instead of the
        predicted window-averaged K for the surfaces and the poses (recorded as `intrinsics_source`). The
        output's intrinsics are normalized, as always.
        """
        b, f, height, width = self._check_inputs(videos, flows_forward, flows_backward)
        videos, flows_backward = videos.float(), flows_backward.float()
        backbone = self.backbone
        unidepth = backbone.unidepth
        x, ratio = unidepth.to_network_input(videos.reshape(b * f, 3, height, width))
        encoded = unidepth.encode(x)
        adapted = VideoAdapters.forward(
            backbone, encoded.features, encoded.tokens, encoded.global_tokens, encoded.camera_tokens, batch=b
        )
        outs = self._decode(adapted.features, adapted.camera_tokens, adapted.global_tokens, tuple(x.shape[-2:]))
        # Per-pixel heads in float32 even under autocast (grid sampling, antialiased resizes, SVD).
        with torch.autocast(videos.device.type, enabled=False):
            return self._heads(videos, flows_backward, intrinsics_pixels, ratio, adapted.features, outs)

    def _decode(
        self, features: list[Tensor], camera_tokens: list[Tensor], global_tokens: list[Tensor], shape: tuple
    ) -> dict[str, Tensor]:
        """The UniDepth decoder on all B·F frames; when training, its depth head in checkpointed chunks.

        `decoder_checkpoint_frames` frames per chunk (see `UniDepthDecoder._depth`): the depth head is per
        image, so the values and gradients are those of the unchunked head up to float rounding, while only
        one chunk's activations (~1.6 GB per frame at the 420×560 token budget) are alive during backward.
        None keeps every activation (faster when memory allows).
        """
        decoder = self.backbone.unidepth.pixel_decoder
        decoder.depth_checkpoint_images = self.decoder_checkpoint_frames
        return decoder(features, camera_tokens, global_tokens, shape)

    def _heads(
        self,
        videos: Tensor,
        flows_backward: Tensor,
        intrinsics_pixels: Tensor | None,
        ratio: float,
        adapted_features: list[Tensor],
        outs: dict[str, Tensor],
    ) -> WindowOutput:
        """Resize back, window intrinsics, confidence masks, surfaces and poses, in float32."""
        b, f, _, height, width = videos.shape
        backbone = self.backbone
        outs = {k: v.float() for k, v in outs.items()}
        features = [x.float() for x in adapted_features]
        flows_backward = flows_backward.float()
        depth = F.interpolate(outs["depth"], size=(height, width), mode="bilinear")
        confidence = F.interpolate(outs["confidence"], size=(height, width), mode="bilinear", antialias=True)
        depths = depth.reshape(b, f, height, width)

        # Window-averaged intrinsics: pixel K at H×W (predicted at the network input size, which is H×W scaled
        # by `ratio`: the decoder's K is pinhole ([0, 0, 1] last row), so only its first two rows scale back by
        # 1 / ratio), then normalized by the one conversion (`normalize_intrinsics`).
        K_network = outs["K"].reshape(b, f, 3, 3).mean(dim=1)
        K_pixels = torch.cat([K_network[:, :2] / ratio, K_network[:, 2:]], dim=1)
        K_norm = normalize_intrinsics(K_pixels, height, width)[:, None].expand(-1, f, -1, -1)
        source = "predicted"
        if intrinsics_pixels is not None:
            K_norm = self._supplied_intrinsics(intrinsics_pixels.to(videos.device), b, f, height, width)
            source = "supplied"

        h, w = features[0].shape[1:3]
        dino = backbone.dino_projector(torch.cat(features, dim=-1))  # (B·F, h, w, hidden)
        weights = correspondence_weights(
            backbone.corr_weighter_perpoint,
            outs["depth_features"].reshape(b, f, h, w, -1),
            dino.reshape(b, f, h, w, -1),
            confidence.reshape(b, f, height, width, 1),
            flows_backward,
        )
        surfaces = unproject(depths, K_norm, normalized=True)
        pose_weights = weights if self.cfg.use_correspondence_weights else torch.ones_like(weights)
        extrinsics = procrustes_poses(surfaces, flows_backward, pose_weights, num_points=self.cfg.num_points)
        return WindowOutput(
            depths, surfaces, K_norm.contiguous(), extrinsics, weights, intrinsics_source=source
        )

    def forward(self, videos: Tensor, flows_forward: Tensor, flows_backward: Tensor) -> WindowOutput:
        return self.forward_window(videos, flows_forward, flows_backward)


def build_model(
    preset_or_config: str | EgoMono4DConfig = "vitl14", device: torch.device | str | None = None
) -> EgoMono4D:
    """`EgoMono4D` from a preset name (`tiny`, `vits14`, `vitl14`) or a config, in eval mode.

    Random-initialized; load weights with `load_official_state_dict`. `device="meta"` builds
    the structure without allocating memory (e.g. to check names and shapes).
    """
    cfg = get_config(preset_or_config)
    if device is not None and str(device) == "meta":
        with torch.device("meta"):
            model = EgoMono4D(cfg)
    else:
        model = EgoMono4D(cfg)
        if device is not None:
            model = model.to(device)
    return model.eval()
