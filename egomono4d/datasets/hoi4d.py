"""HOI4D as distributed (HOI4D-Instructions): sequences
`ZY2021080000*/H*/C*/N*/S*/s*/T*/` with `align_rgb/%05d.jpg` and `align_depth/%05d.png`
(decoded from `image.mp4` / `depth_video.avi` by the toolkit's `utils/decode.py`; depth 16-bit
millimetres, aligned to the RGB frames) and camera intrinsics
`camera_params/ZY2021080000*/intrin.npy` (3x3 pixels). An RGB-D source: ingest it with depth
and shards carry it for `depth.source: provided`. One clip per sequence (a whole HOI4D sequence
is one task, ~10 s at 15 fps); its object category comes from the `C*` folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egomono4d.datasets.source import SourceVideo
from egomono4d.io.annotation import Annotation

__all__ = ["CATEGORIES", "DATASET", "FPS", "find_hoi4d_sequences"]

DATASET = "hoi4d"
FPS = 15.0
# C<i> → object category (HOI4D-Instructions README)
CATEGORIES = ("", "ToyCar", "Mug", "Laptop", "StorageFurniture", "Bottle", "Safe", "Bowl", "Bucket", "Scissors",
              "", "Pliers", "Kettle", "Knife", "TrashCan", "", "", "Lamp", "Stapler", "", "Chair")  # fmt: skip


def find_hoi4d_sequences(root: str | Path) -> tuple[list[Annotation], dict[str, SourceVideo]]:
    """Every sequence under `root` that has `align_rgb/` → (one annotation per sequence, its source)."""
    root = Path(root)
    annotations, sources = [], {}
    for rgb in sorted(root.glob("ZY*/H*/C*/N*/S*/s*/T*/align_rgb")):
        sequence = rgb.parent
        video_id = str(sequence.relative_to(root))
        parts = sequence.relative_to(root).parts
        numbers = sorted(int(p.stem) for p in rgb.glob("*.jpg") if p.stem.isdigit())
        camera = parts[0]
        K_path = root / "camera_params" / camera / "intrin.npy"
        error = ""
        K = None
        try:
            K = np.load(K_path).astype(np.float64).reshape(3, 3)
        except (OSError, ValueError) as failure:
            error = f"{K_path}: HOI4D intrinsics missing or unreadable ({failure})"
        if not numbers:
            error = f"{rgb}: no frames (decode image.mp4 with the HOI4D toolkit first)"
        elif numbers != list(range(numbers[0], numbers[0] + len(numbers))):
            error = f"{rgb}: frame numbers are not contiguous from {numbers[0]}"
        category = parts[2][1:]
        noun = CATEGORIES[int(category)] if category.isdigit() and int(category) < len(CATEGORIES) else parts[2]
        first = numbers[0] if numbers else 0
        sources[video_id] = SourceVideo(
            video_id, "frames", str(rgb), len(numbers), FPS, FPS, pattern="%05d.jpg", first_number=first,
            depth=str(sequence / "align_depth"), depth_pattern="%05d.png",
            intrinsics=None if K is None else tuple(tuple(r) for r in K.tolist()), error=error,
        )  # fmt: skip
        annotations.append(Annotation(
            dataset=DATASET, annotation_id=video_id.replace("/", "-"), video_id=video_id, start_frame=first,
            stop_frame=first + max(len(numbers), 1) - 1, start_time=0.0, stop_time=max(len(numbers) - 1, 0) / FPS,
            frame_base=first, participant_id=parts[1], noun=noun, split=parts[6],
        ))  # fmt: skip
    return annotations, sources
