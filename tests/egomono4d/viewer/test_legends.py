"""Issue 20 item 9: `view --png` legends — the depth colour bar (turbo from near to far, values in the clip's
unit), flying pixels drawn and named on the depth panel, and one frame for every 2D panel (the confidence
panel said "frame 1" while the others showed frame 0)."""

from __future__ import annotations

import cv2
import numpy as np

from egomono4d.viewer.draw import FLYING_COLOR, color_bar, depth_range
from egomono4d.viewer.snapshot import confidence_panel, default_frame, depth_panel, snapshot
from tests.egomono4d.export.sample_clip import make_clip

PANEL = (60, 80)


def turbo(value: int) -> tuple[int, ...]:
    return tuple(int(v) for v in cv2.applyColorMap(np.uint8([[value]]), cv2.COLORMAP_TURBO)[0, 0, ::-1])


def test_depth_range_is_the_2_98_percentiles_of_valid_depth():
    depth = np.arange(1, 101, dtype=np.float32).reshape(10, 10)
    depth[0, 0] = 0.0  # no depth: not part of the range
    lo, hi = depth_range(depth)
    assert np.isclose(lo, np.percentile(np.arange(2, 101), 2)) and np.isclose(hi, np.percentile(np.arange(2, 101), 98))


def test_color_bar_runs_from_near_to_far():
    bar = color_bar(80, 0.5, 3.0, "m")
    assert tuple(bar[5, 0]) == turbo(0) and tuple(bar[5, -1]) == turbo(255)


def test_depth_panel_paints_flying_pixels_and_carries_bar_and_legend():
    clip = make_clip(num_frames=3, height=24, width=32)  # flying: the last two rows
    panel = depth_panel(clip, 1, PANEL, "m")
    assert panel.shape[0] > PANEL[0]  # the colour bar and the legend sit below the depth image
    body = panel[: PANEL[0]]
    magenta = (body == FLYING_COLOR).all(-1)
    rows = np.flatnonzero(magenta.any(1))
    assert rows.min() >= PANEL[0] - 2 * PANEL[0] // 24 - 1  # only the flying rows (scaled x2.5)
    assert magenta[-1].mean() > 0.9
    legend = panel[-20:]
    assert (legend == FLYING_COLOR).all(-1).sum() > 50  # the legend's swatch
    bar = panel[PANEL[0]: PANEL[0] + 34]
    assert tuple(bar[5, 0]) == turbo(0) and tuple(bar[5, -1]) == turbo(255)


def test_every_2d_panel_shows_the_same_frame():
    clip = make_clip(num_frames=3)
    assert default_frame(clip) == 1  # frame 0 has no confidence (no previous frame)
    zero = confidence_panel(clip, 0, PANEL)[: PANEL[0]]
    assert (zero[PANEL[0] // 2:] == 200).all()  # frame 0: a grey panel that says so, never frame 1's confidence
    one = confidence_panel(clip, 1, PANEL)[: PANEL[0]]
    assert not (one[PANEL[0] // 2:] == 200).all()
    image = snapshot(clip, width=320)
    assert image.shape[0] == 240 and image.dtype == np.uint8
