"""Stage adapters without Ray: windows of several clips share forwards; the stand-in is valid."""

from __future__ import annotations

import numpy as np

from egomono4d.io.clip import Clip, ClipMetadata
from service.reconstruct.predictors import SerializedPredictor, StandInPredictor
from service.reconstruct.stages import PreparedClip, infer_clips


class Recording(StandInPredictor):
    def __init__(self):
        super().__init__(0.0)
        self.batches = []

    def forward_window(self, videos, flows_forward, flows_backward, **extras):
        self.batches.append(videos.shape[0])
        return super().forward_window(videos, flows_forward, flows_backward, **extras)


def prepared(key: str, T: int, windows):
    frames = np.zeros((T, 16, 24, 3), np.uint8)
    K = np.array([[20.0, 0, 12], [0, 20.0, 8], [0, 0, 1]])
    return PreparedClip("s", Clip(key, frames, ClipMetadata(), intrinsics=K), windows)


def test_windows_of_several_clips_share_forwards():
    rec = Recording()
    clips = [prepared("a", 7, [(0, 4), (3, 7)]), prepared("b", 7, [(0, 4), (3, 7)]), prepared("c", 3, [(0, 3)])]
    out = infer_clips(SerializedPredictor(rec), clips, batch_windows=4)
    assert rec.batches == [4, 1]  # a's and b's 4 windows in one forward; c's shorter window alone
    assert [tuple(o.output.depths.shape) for o in out] == [(2, 4, 16, 24), (2, 4, 16, 24), (1, 3, 16, 24)]
    # the stand-in reports the supplied camera (normalized) and identity poses
    np.testing.assert_allclose(out[0].output.intrinsics[0, 0], [[20 / 24, 0, 0.5], [0, 20 / 16, 0.5], [0, 0, 1]],
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(out[2].output.extrinsics[0], np.tile(np.eye(4), (3, 1, 1)))
    assert out[0].output.weights.shape == (2, 3, 16, 24) and out[0].model == "stand_in"


def test_forwards_are_serialized_across_replica_threads():
    import threading
    import time

    class Probe:
        name, checkpoint_hash = "probe", "none"

        def __init__(self):
            self.inside = 0
            self.max_inside = 0

        def forward_window(self, *args):
            self.inside += 1
            self.max_inside = max(self.max_inside, self.inside)
            time.sleep(0.02)  # give the other thread every chance to enter
            self.inside -= 1

    probe = Probe()
    pred = SerializedPredictor(probe)
    threads = [threading.Thread(target=pred.forward_window) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert probe.max_inside == 1  # one accelerator: never two forwards at once
