"""The camera-path plot's scale bar: a round length in the positions' unit, drawn at that length, labelled."""

from __future__ import annotations

import numpy as np

from egomono4d.viewer.draw import scale_bar, trajectory_plot


def test_scale_bar_is_a_round_length_with_its_unit():
    assert scale_bar(0.9, "m") == (0.2, "0.2 m")  # half extent 0.45 -> 0.2 (0.5 would not fit)
    assert scale_bar(2.0, "m") == (1.0, "1 m")
    length, label = scale_bar(30.0, "units (up to scale)")
    assert length == 10.0 and label == "10 units (up to scale)"


def test_bar_drawn_at_the_labelled_length():
    t = np.linspace(0, 1, 20)
    path = np.stack([t, np.zeros_like(t), np.zeros_like(t)], -1)  # 1 m along x: extent 0.5 m from the centre
    h, w = 200, 300
    image = trajectory_plot({"camera": path}, size=(h, w), unit="m")
    pixels_per_metre = (min(h, w) / 2 - 40) / 0.5
    length, _ = scale_bar(0.5, "m")
    row = (image[h - 16] == 0).all(-1)  # the bar is the only black line on that row
    columns = np.flatnonzero(row)
    assert columns[0] == 20 and columns[-1] - columns[0] == round(pixels_per_metre * length)
    plain = trajectory_plot({"camera": path}, size=(h, w), unit="")
    assert (image[h - 34 : h - 18] != plain[h - 34 : h - 18]).any()  # the unit is written next to the number
