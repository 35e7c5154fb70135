"""One sample of the dataset, synthetic or real: a map, a past and its futures in the canonical frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Sample:
    """One sample in the canonical frame (origin = present, moving along +y, map centred on the present)."""

    index: int
    source: str  # "synthetic" | "kitti"
    map: np.ndarray  # (360, 360) uint8 labels 0 background, 1 road, 2 sidewalk; row 180 + 2y, column 180 + 2x
    past: np.ndarray  # (20, 2) float32 metres, past[-1] == (0, 0), past[-5] on the negative y axis
    futures: np.ndarray  # (F, 40, 2) float32 metres, F in 1..5
    # kitti: video, track, cls, start, protocol, zeroed; synthetic: branches, unreachable, lanes;
    # convert --format tracks: scene, track, cls, start, zeroed (map: none with --no-map); av2: scenario,
    # track, cls, city, focal, start, zeroed
    tags: dict[str, str] = field(default_factory=dict)
