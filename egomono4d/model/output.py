"""`WindowOutput`: what one forward pass over a window of F frames returns.

Shared by the network (`EgoMono4D.forward_window`), the provided-depth path (RGB-D clips), the per-clip fit,
the replica's answer to the finish stage and the stitching of windows into clips, so that all of them speak
one type. Its compact form (`WindowOutput.compact`) is what a replica ships: surfaces derived rather than
stored, confidences in float16.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import torch
from jaxtyping import Float
from torch import Tensor

from egomono4d.geometry import unproject

INTRINSICS_SOURCES = ("predicted", "supplied")

_STORED = ("depths", "intrinsics", "extrinsics", "weights")  # the tensors every output stores

_RAYS: OrderedDict[tuple, Tensor] = OrderedDict()  # (dtypes, device, size, K's bytes) -> (H, W, 3) unit-depth rays
_RAYS_KEEP = 8  # cameras remembered per process (a clip needs one, or one per window while it is refined)
_RAYS_LOCK = threading.Lock()


def _rays(K: Tensor, depth_dtype: torch.dtype, height: int, width: int) -> Tensor:
    """(H, W, 3) points at unit z-depth of normalized K (3, 3): `unproject(ones, K, normalized=True)`, so
    `_rays(K) * depth[..., None]` is `unproject(depth, K)` bit for bit. Cached for the last `_RAYS_KEEP` cameras."""
    key = (K.dtype, depth_dtype, str(K.device), height, width, K.detach().cpu().numpy().tobytes())
    with _RAYS_LOCK:
        rays = _RAYS.get(key)
        if rays is not None:
            _RAYS.move_to_end(key)
            return rays
    rays = unproject(torch.ones(height, width, dtype=depth_dtype, device=K.device), K, normalized=True)
    with _RAYS_LOCK:
        _RAYS[key] = rays
        while len(_RAYS) > _RAYS_KEEP:
            _RAYS.popitem(last=False)
    return rays


class WindowOutput:
    """Per-window predictions, batched over B windows of F frames at H×W.

    depths:      (B, F, H, W)     z-depth, in the window's own (arbitrary) scale
    surfaces:    (B, F, H, W, 3)  camera-space points of each frame. Stored as given (the network's own, what
                 the losses read); given as None they are *derived*: `unproject(depths, intrinsics,
                 normalized=True)`, computed on first read and kept (`surfaces_derived` is then True).
    intrinsics:  (B, F, 3, 3)     **normalized** intrinsics (fx/W, fy/H, cx/W, cy/H)
    extrinsics:  (B, F, 4, 4)     camera-to-world, frame 0 of the window = identity
    weights:     (B, F-1, H, W)   confidence in (0, 1) of pair (t, t+1), on frame t+1's pixels
    intrinsics_source: "predicted" (the network's window-averaged K) or "supplied" (given by the caller)

    Pickling an output with derived surfaces leaves them out (they are recomputed where they are read), so a
    shipped output carries only what it stores.
    """

    def __init__(
        self,
        depths: Float[Tensor, "batch frame height width"],
        surfaces: Float[Tensor, "batch frame height width 3"] | None,
        intrinsics: Float[Tensor, "batch frame 3 3"],
        extrinsics: Float[Tensor, "batch frame 4 4"],
        weights: Float[Tensor, "batch pair height width"],
        intrinsics_source: str = "predicted",
    ) -> None:
        self.depths = depths
        self.intrinsics = intrinsics
        self.extrinsics = extrinsics
        self.weights = weights
        self.intrinsics_source = intrinsics_source
        self.surfaces_derived = surfaces is None
        self._surfaces = surfaces

    @property
    def surfaces(self) -> Float[Tensor, "batch frame height width 3"]:
        """(B, F, H, W, 3) camera-space points: the stored ones, else `unproject(depths, K)` (made once)."""
        if self._surfaces is None:
            self._surfaces = unproject(self.depths, self.intrinsics, normalized=True)
        return self._surfaces

    def frame_surfaces(self, frames: int | slice, window: int = 0, pixels: tuple[slice, slice] | None = None) -> Tensor:
        """Camera-space points of window `window`'s local `frames` ((H, W, 3) for an int, (n, H, W, 3) for a slice):
        a slice of the stored or already-made surfaces, else unprojected for those frames only and **not kept**.
        What a reader of a few frames calls (the clip refinement), so a clip's derived surfaces — 12 bytes per
        pixel per window frame — are never all held at once. The unit-depth rays of a camera are made once per
        process (`_rays`: a clip has one camera, or one per window), so each call is one product, equal to
        `unproject(depth, K)`'s own last step. `pixels` (rows, columns), e.g. a stride grid: only those pixels
        (..., h', w', 3), the same values as the full map's slice."""
        rows, cols = pixels if pixels is not None else (slice(None), slice(None))
        if self._surfaces is not None:
            return self._surfaces[window, frames][..., rows, cols, :]
        depth, K = self.depths[window, frames], self.intrinsics[window, frames]
        if K.ndim == 3 and K.shape[0] > 0 and bool((K == K[:1]).all()):
            K = K[0]  # one camera for the frames: one set of rays
        if K.ndim == 3 or depth.requires_grad or K.requires_grad:
            return unproject(depth, K, normalized=True)[..., rows, cols, :]
        dtype = torch.promote_types(depth.dtype, K.dtype)
        rays = _rays(K, depth.dtype, *depth.shape[-2:])[rows, cols]
        depth = depth[..., rows, cols].to(dtype)
        # x, y and z planes, as `unproject` lays them out (its einsum's layout): `T @ points^T` over them is a
        # contiguous product (the stitching's `_place`), ~3x faster than over interleaved xyz
        out = torch.empty((3, *depth.shape), dtype=dtype, device=depth.device).movedim(0, -1)
        return torch.mul(rays, depth[..., None], out=out)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        if self.surfaces_derived:
            state["_surfaces"] = None  # derived: recomputed on the other side, never shipped
        return state

    def __repr__(self) -> str:
        shapes = ", ".join(f"{n}={tuple(getattr(self, n).shape)}" for n in _STORED)
        return (f"WindowOutput({shapes}, surfaces={'derived' if self.surfaces_derived else 'stored'}, "
                f"intrinsics_source={self.intrinsics_source!r})")  # fmt: skip

    def _map(self, fn) -> WindowOutput:
        """`fn` applied to every stored tensor (surfaces too when stored). Derived surfaces stay derived; ones
        already made are carried (`fn` of them) when `fn` keeps the dtypes of depths and K — a slice or a move,
        whose result is what deriving again would give, so `select` / `to` never pay the unprojection twice."""
        tensors = {n: fn(getattr(self, n)) for n in _STORED}
        out = WindowOutput(**tensors, surfaces=None if self.surfaces_derived else fn(self._surfaces),
                           intrinsics_source=self.intrinsics_source)  # fmt: skip
        same_inputs = tensors["depths"].dtype == self.depths.dtype and tensors["intrinsics"].dtype == self.intrinsics.dtype
        if self.surfaces_derived and self._surfaces is not None and same_inputs:
            out._surfaces = fn(self._surfaces)
        return out

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> WindowOutput:
        """The output on `device` in `dtype`; itself when every stored tensor is already there (as `Tensor.to`),
        so its derived surfaces, made or not, are never made again."""
        stored = [getattr(self, n) for n in _STORED] + ([] if self.surfaces_derived else [self._surfaces])
        target = None if device is None else torch.device(device)
        if all((dtype is None or t.dtype == dtype) and (target is None or t.device == target) for t in stored):
            return self
        return self._map(lambda v: v.to(device=device, dtype=dtype))

    def select(self, index: int | slice) -> WindowOutput:
        """Windows `index` of the batch (keeps the batch dimension for a slice)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return self._map(lambda v: v[index])

    def compact(self) -> WindowOutput:
        """The form a replica ships to the finish stage, on the CPU: depths, K and poses float32, weights float16
        (confidences in (0, 1): float16 keeps about 3 significant digits), surfaces derived (not stored) —
        6 bytes per pixel per frame instead of 20. Every tensor gets its own storage (a view of a larger
        batch would pickle the whole batch). `.to(dtype=torch.float32)` gives float32 weights back (exact)."""
        return WindowOutput(
            depths=self.depths.to("cpu", torch.float32, copy=True),
            surfaces=None,
            intrinsics=self.intrinsics.to("cpu", torch.float32, copy=True),
            extrinsics=self.extrinsics.to("cpu", torch.float32, copy=True),
            weights=self.weights.to("cpu", torch.float16, copy=True),
            intrinsics_source=self.intrinsics_source,
        )

    @staticmethod
    def concatenate(outputs: list[WindowOutput]) -> WindowOutput:
        """Concatenate along the batch dimension (all parts must share one intrinsics source); the surfaces stay
        derived when every part's are."""
        if not outputs:
            raise ValueError("WindowOutput.concatenate needs at least one output")
        sources = {o.intrinsics_source for o in outputs}
        if len(sources) != 1:
            raise ValueError(
                f"cannot concatenate windows with different intrinsics sources {sorted(sources)}"
            )
        derived = all(o.surfaces_derived for o in outputs)
        return WindowOutput(
            **{n: torch.cat([getattr(o, n) for o in outputs]) for n in _STORED},
            surfaces=None if derived else torch.cat([o.surfaces for o in outputs]),
            intrinsics_source=sources.pop(),
        )
