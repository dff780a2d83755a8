"""Pictures drawn with OpenCV/numpy only (no matplotlib): previews, trajectory plots, track overlays.

All images are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np

PALETTE = [(230, 57, 70), (29, 161, 242), (46, 196, 102), (255, 183, 3), (155, 89, 182), (52, 73, 94)]


def colorize(values: np.ndarray, valid: np.ndarray | None = None, *, lo: float | None = None, hi: float | None = None,
             colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:  # fmt: skip
    """(H, W) scalars → (H, W, 3) uint8 RGB; percentile 2–98 range unless lo/hi given; invalid = black."""
    values = np.asarray(values, dtype=np.float64)
    valid = np.isfinite(values) if valid is None else (np.asarray(valid, bool) & np.isfinite(values))
    if lo is None or hi is None:
        lo_p, hi_p = np.percentile(values[valid], (2, 98)) if valid.any() else (0.0, 1.0)
        lo = lo_p if lo is None else lo
        hi = hi_p if hi is None else hi
    scaled = np.clip((np.nan_to_num(values) - lo) / max(hi - lo, 1e-12), 0, 1)
    image = cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)[..., ::-1].copy()
    image[~valid] = 0
    return image


def depth_preview(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) depth → turbo colour map (near = blue, far = red), invalid black."""
    return colorize(depth, None if valid is None else valid & (depth > 0))


FLYING_COLOR = (255, 0, 255)  # magenta: flying pixels on the depth panel


def depth_range(depth: np.ndarray, valid: np.ndarray | None = None) -> tuple[float, float]:
    """The (near, far) of a depth map's colour map: percentiles 2 and 98 of its valid positive depths."""
    depth = np.asarray(depth, np.float64)
    ok = np.isfinite(depth) & (depth > 0) & (True if valid is None else np.asarray(valid, bool))
    if not ok.any():
        return 0.0, 1.0
    lo, hi = np.percentile(depth[ok], (2, 98))
    return float(lo), float(max(hi, lo + 1e-9))


def color_bar(width: int, lo: float, hi: float, unit: str, *, colormap: int = cv2.COLORMAP_TURBO,
              height: int = 34) -> np.ndarray:
    """A horizontal colour bar (height, width, 3) uint8: the colour map from `lo` (left) to `hi` (right),
    both values labelled in `unit`."""
    bar = np.full((height, width, 3), 255, np.uint8)
    ramp = cv2.applyColorMap(np.linspace(0, 255, width).astype(np.uint8)[None], colormap)[0, :, ::-1]
    bar[2:14] = ramp[None]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.38
    left, right = f"{lo:.3g} {unit}".strip(), f"{hi:.3g} {unit}".strip()
    cv2.putText(bar, left, (2, height - 6), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(right, font, scale, 1)
    cv2.putText(bar, right, (width - tw - 2, height - 6), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def legend_swatch(width: int, color, text: str, height: int = 20) -> np.ndarray:
    """A one-line legend (height, width, 3) uint8: a `color` square then `text`."""
    out = np.full((height, width, 3), 255, np.uint8)
    cv2.rectangle(out, (3, 4), (15, height - 4), tuple(int(c) for c in color), -1)
    cv2.putText(out, text, (20, height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def confidence_preview(confidence: np.ndarray) -> np.ndarray:
    """(H, W) confidence in [0, 1] → grey-to-yellow colour map on the fixed range [0, 1]."""
    return colorize(confidence, lo=0.0, hi=1.0, colormap=cv2.COLORMAP_VIRIDIS)


def label(image: np.ndarray, text: str) -> np.ndarray:
    """A copy of `image` with `text` in a dark band at the top-left."""
    out = np.ascontiguousarray(image).copy()
    scale = max(0.35, out.shape[1] / 900)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (w + 6, h + base + 6), (0, 0, 0), -1)
    cv2.putText(out, text, (3, h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def grid(images: list[np.ndarray], columns: int, pad: int = 4) -> np.ndarray:
    """Tile images (resized to the first one's size) in a grid with white padding."""
    h, w = images[0].shape[:2]
    tiles = [cv2.resize(np.ascontiguousarray(i), (w, h), interpolation=cv2.INTER_AREA) if i.shape[:2] != (h, w) else i
             for i in images]  # fmt: skip
    rows = -(-len(tiles) // columns)
    canvas = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, 3), 255, np.uint8)
    for index, tile in enumerate(tiles):
        r, c = divmod(index, columns)
        canvas[pad + r * (h + pad) : pad + r * (h + pad) + h, pad + c * (w + pad) : pad + c * (w + pad) + w] = tile
    return canvas


def draw_tracks(frame: np.ndarray, tracks_2d: np.ndarray, visible: np.ndarray, *, upto: int | None = None,
                max_tracks: int = 200) -> np.ndarray:  # fmt: skip
    """Overlay 2D trajectories (T, N, 2) pixels (continuous coords) up to frame `upto` on a frame."""
    out = np.ascontiguousarray(frame).copy()
    t_end = tracks_2d.shape[0] if upto is None else upto + 1
    n = tracks_2d.shape[1]
    chosen = np.linspace(0, n - 1, min(n, max_tracks)).astype(int) if n else []
    for k, index in enumerate(chosen):
        color = PALETTE[k % len(PALETTE)]
        pts = tracks_2d[:t_end, index]
        vis = visible[:t_end, index] & np.isfinite(pts).all(-1)
        for a in range(t_end - 1):
            if vis[a] and vis[a + 1]:
                p0, p1 = (tuple(int(v) for v in np.round(pts[a] - 0.5)), tuple(int(v) for v in np.round(pts[a + 1] - 0.5)))
                cv2.line(out, p0, p1, color, 1, cv2.LINE_AA)
        if t_end and vis[t_end - 1]:
            cv2.circle(out, tuple(int(v) for v in np.round(pts[t_end - 1] - 0.5)), 2, color, -1, cv2.LINE_AA)
    return out


def scale_bar(extent: float, unit: str) -> tuple[float, str]:
    """(length, label) of a plot's scale bar: the largest 1/2/5 × 10^k not above half the `extent`
    (in the positions' unit), labelled with its `unit` (`"0.2 m"`, `"5 units (up to scale)"`)."""
    half = max(float(extent) / 2, 1e-12)
    power = 10.0 ** np.floor(np.log10(half))
    length = max(m * power for m in (1.0, 2.0, 5.0) if m * power <= half * (1 + 1e-9))
    return length, f"{length:.3g} {unit}".strip()


def trajectory_plot(
    paths: dict[str, np.ndarray], size: tuple[int, int] = (360, 480), title: str = "", unit: str = "units"
) -> np.ndarray:
    """Top view of camera paths {name: (T, 3) positions} on their two main axes (shared scale).

    Axes come from a PCA of all positions together, so the largest motion spans the plot.
    Start of each path: a circle; end: a square. The scale bar (bottom left) says its length in
    `unit`, the unit of the positions: `"m"` for metric poses, `"units (up to scale)"` for a
    monocular reconstruction. Returns (H, W, 3) uint8 RGB.
    """
    h, w = size
    canvas = np.full((h, w, 3), 255, np.uint8)
    allp = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in paths.values()]) if paths else np.zeros((1, 3))
    centre = allp.mean(0)
    _, _, vt = np.linalg.svd(allp - centre, full_matrices=False) if len(allp) > 1 else (None, None, np.eye(3))
    axes = vt[:2] if vt.shape[0] >= 2 else np.eye(3)[:2]
    flat = {name: (np.asarray(p, np.float64).reshape(-1, 3) - centre) @ axes.T for name, p in paths.items()}
    extent = max(1e-9, max((np.abs(f).max() for f in flat.values() if f.size), default=1e-9))
    margin = 40
    scale = (min(h, w) / 2 - margin) / extent
    to_px = lambda xy: (round(w / 2 + xy[0] * scale), round(h / 2 - xy[1] * scale))
    bar, bar_label = scale_bar(extent, unit)
    cv2.line(canvas, (margin // 2, h - 16), (margin // 2 + round(scale * bar), h - 16), (0, 0, 0), 1)
    cv2.putText(canvas, bar_label, (margin // 2, h - 22), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (name, xy) in enumerate(flat.items()):
        color = PALETTE[k % len(PALETTE)]
        pts = [to_px(p) for p in xy]
        for a, b in itertools.pairwise(pts):
            cv2.line(canvas, a, b, color, 2, cv2.LINE_AA)
        if pts:
            cv2.circle(canvas, pts[0], 5, color, 2, cv2.LINE_AA)
            cv2.rectangle(canvas, (pts[-1][0] - 4, pts[-1][1] - 4), (pts[-1][0] + 4, pts[-1][1] + 4), color, -1)
        cv2.putText(canvas, name, (10, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (w - 10 - 8 * len(title), h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_png(path, image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG (OSError naming the path on failure)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
