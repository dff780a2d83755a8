"""`bench pipeline`'s steady-state rate: the middle half of the clip events, so a late first clip whose
pipelined successors arrive in a burst does not inflate it (the old "from the first clip" rate did)."""

from __future__ import annotations

import math

from service.bench.pipeline import steady_fps


def test_steady_rate_is_the_middle_half_and_ignores_a_burst_behind_a_late_first_clip():
    # 12 clips of 40 frames, one every 0.5 s (80 frames/s) ...
    even = [0.5 * k for k in range(12)]
    assert math.isclose(steady_fps(even, 40), 80.0)
    # ... but the first finished late and the next three came in a burst right after it: from the first clip
    # the rate reads 11 clips / 4.0 s = 110 frames/s; the middle half (events 3..8) still reads 80
    late = [1.5, 1.51, 1.52, 1.53] + [0.5 * k for k in range(4, 12)]
    assert math.isclose((len(late) - 1) * 40 / (late[-1] - late[0]), 110.0, rel_tol=1e-2)
    assert math.isclose(steady_fps(late, 40), 5 * 40 / (late[8] - late[3]))
    assert steady_fps(late, 40) < 1.05 * 80.0
    assert math.isnan(steady_fps([0.0, 1.0], 40)) and math.isnan(steady_fps([1.0, 1.0, 1.0, 1.0], 40))
