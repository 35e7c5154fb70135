"""Which stationary filter should fit-chain apply to a new dataset? Kinematics of chains fitted with
`--min-speed` 0 (off), 0.5, 1, 2 and 3 m/s (still stretches of 1 s cut out) against the real tracks.

KITTI stands in for any dataset with parked cars (under MANTRA's protocol 3912 of the 8613 train windows
have a still past). Chains are fitted on the train vehicle tracks (C = 40, N = 2, seed 0) and sampled as 6 s
trajectories (60 points); the real reference is every train vehicle window, and the moving ones (windows whose
past MANTRA does not zero). Columns: mean speed, share of trajectories slower than 0.5 m/s on average
("parked"), W1 (Wasserstein-1, bench/kinematics.py) of speed, acceleration and yaw rate against the moving
windows, and stop-and-go.

    python bench/stationary.py [KITTI_DIR] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from kinematics import WINDOW, kinematics, w1

from synthtraj import kitti
from synthtraj.datasets import fit_chain

SPEEDS = (0.0, 0.5, 1.0, 2.0, 3.0)  # m/s


def row(name: str, xy: np.ndarray, ref: dict) -> str:
    k = kinematics(xy)
    mean = np.linalg.norm(np.diff(xy, axis=1), axis=-1).mean(1) * 10  # (B,) m/s
    cells = [f"{k['speed'].mean():.2f}", f"{100 * (mean < 0.5).mean():.1f} %"]
    cells += [f"{w1(ref[q], k[q]):.3f}" for q in ("speed", "accel", "yaw")] if ref else ["–"] * 3
    return f"| {name} | {' | '.join(cells)} | {100 * k['stop_go'].mean():.1f} % |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kitti", nargs="?", default=os.environ.get("SYNTHTRAJ_KITTI", "../shared/data/kitti"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    tracks = kitti.load_tracks(Path(args.kitti), "train", kitti.VEHICLES)
    wins = [(t, s) for t in tracks for s in range(kitti.window_count(len(t.xy)))]
    real = np.stack([t.xy[s : s + WINDOW] for t, s in wins])  # (B, 60, 2)
    past = real[:, :20]
    moving = real[~((past.var(1) < kitti.STATIONARY_VAR).all(-1))]
    ref = kinematics(moving)
    print("| source | mean speed m/s | parked (< 0.5 m/s) | W1 speed | W1 accel | W1 yaw | stop-and-go |")
    print("|---|---|---|---|---|---|---|")
    print(row(f"KITTI train vehicle windows, all {len(real)}", real, {}))
    print(row(f"KITTI train vehicle windows, moving {len(moving)}", moving, {}))
    for v in SPEEDS:
        chain = fit_chain([t.xy for t in tracks], min_speed=v)
        xy = chain.sample(len(real), WINDOW - 1, np.random.default_rng(args.seed))
        print(row(f"chain, --min-speed {v:g} ({chain.meta['offsets_kept']} offsets)", xy, ref))


if __name__ == "__main__":
    main()
