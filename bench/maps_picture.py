"""Side-by-side picture of real and synthetic maps: docs/maps-kitti-vs-synthetic.png.

    python bench/maps_picture.py REAL_SHARDS SYNTHETIC_SHARDS [-o docs/maps-kitti-vs-synthetic.png] [--n 12]

The first rows hold --n real samples, evenly spaced over REAL_SHARDS (a `synthtraj convert --split train
--protocol clean` folder), the last rows --n synthetic ones evenly spaced over SYNTHETIC_SHARDS (the default
`synthtraj generate` run), each drawn like `inspect --png` (forward up, road purple, sidewalk pink).
"""

from __future__ import annotations

import argparse

import numpy as np

from synthtraj.reports.drawing import grid, render_sample, write_png
from synthtraj.store.shards import ShardReader


def picks(path: str, n: int) -> list:
    """n samples evenly spaced over a shard directory."""
    reader = ShardReader(path)
    return [reader[int(i)] for i in np.linspace(0, len(reader) - 1, n).round().astype(int)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("real")
    ap.add_argument("synthetic")
    ap.add_argument("-o", "--output", default="docs/maps-kitti-vs-synthetic.png")
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--cols", type=int, default=6)
    ap.add_argument("--size", type=int, default=200)
    args = ap.parse_args()
    panels = [render_sample(s, args.size) for s in picks(args.real, args.n) + picks(args.synthetic, args.n)]
    print(write_png(args.output, grid(panels, args.cols)))


if __name__ == "__main__":
    main()
