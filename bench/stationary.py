"""Which stationary filter should fit-chain apply to a new dataset? Kinematics of chains fitted with
`--min-speed` 0 (off), 0.5, 1, 2 and 3 m/s (still stretches of 1 s cut out) against the real tracks.

KITTI stands in for any dataset with parked cars (under MANTRA's protocol 3912 of the 8613 train windows
have a still past). Chains are fitted on the train vehicle tracks (`--clusters`, default the embedded
chain's C = 80; N = 2, seed 0) and sampled as 6 s trajectories (60 points); the real reference is every train
vehicle window, and the moving ones (windows whose past MANTRA does not zero). Columns: mean speed, share of
trajectories slower than 0.5 m/s on average ("parked"), W1 (Wasserstein-1, synthtraj.reports.compare) of
speed, acceleration and yaw rate against the moving windows, and stop-and-go. A second table: past speeds of
generated samples (`--generate N`, default 2000; generate's default options) from chains fitted without and
with the default filter, against the windows.

    python bench/stationary.py [KITTI_DIR] [--seed 0] [--generate 2000] [--clusters 80]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from synthtraj.datasets import FIT_MIN_SPEED, fit_chain
from synthtraj.generator.samples import GeneratorConfig, generate_samples
from synthtraj.geometry import FUTURE_LEN, PAST_LEN
from synthtraj.options import CLUSTERS
from synthtraj.reports import compare
from synthtraj.sources import kitti

SPEEDS = (0.0, 0.5, 1.0, 2.0, 3.0)  # m/s
WINDOW = PAST_LEN + FUTURE_LEN  # 60 points = 6 s


def kinematics(xy: np.ndarray) -> dict[str, np.ndarray]:
    """compare's motion measurements of trajectories (B, 60, 2) metres, each flattened, NaN (steps or windows
    that do not count) left out."""
    return {k: v[~np.isnan(v)] for k, v in compare.motion(xy, compare.CompareConfig()).items()}


def row(name: str, xy: np.ndarray, ref: dict) -> str:
    k = kinematics(xy)
    mean = np.linalg.norm(np.diff(xy, axis=1), axis=-1).mean(1) * 10  # (B,) m/s
    cells = [f"{k['speed'].mean():.2f}", f"{100 * (mean < 0.5).mean():.1f} %"]
    motion = ("speed", "acceleration", "yaw_rate")
    cells += [f"{compare.w1(ref[q], k[q]):.3f}" if ref else "–" for q in motion]
    return f"| {name} | {' | '.join(cells)} | {100 * k['stop_and_go'].mean():.1f} % |"


def speeds(name: str, past: np.ndarray, future: np.ndarray) -> str:
    """Row of mean speeds per sample: past (B, 20, 2), future (B, 40, 2) metres."""
    ps = np.linalg.norm(np.diff(past, axis=1), axis=-1).mean(1) * 10
    fs = np.linalg.norm(np.diff(future, axis=1), axis=-1).mean(1) * 10
    return (f"| {name} | {ps.mean():.2f} | {np.median(ps):.2f} | {np.percentile(ps, 95):.2f} | "
            f"{100 * (ps < 0.5).mean():.1f} % | {fs.mean():.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kitti", nargs="?", default=os.environ.get("SYNTHTRAJ_KITTI"),
                    help="MANTRA-format KITTI folder (default: $SYNTHTRAJ_KITTI)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--generate", type=int, default=2000, help="generated samples per chain (0: none)")
    ap.add_argument("--clusters", type=int, default=CLUSTERS, help="K-means clusters C (the paper: 40)")
    args = ap.parse_args()
    if args.kitti is None:
        ap.error("name the KITTI folder or set SYNTHTRAJ_KITTI")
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
        chain = fit_chain([t.xy for t in tracks], min_speed=v, clusters=args.clusters)
        xy = chain.sample(len(real), WINDOW - 1, np.random.default_rng(args.seed))
        print(row(f"chain, --min-speed {v:g} ({chain.meta['offsets']} offsets)", xy, ref))
    if args.generate:
        print("\n| set | past speed mean m/s | median | p95 | pasts < 0.5 m/s | future speed mean |")
        print("|---|---|---|---|---|---|")
        print(speeds(f"KITTI train vehicle windows, all {len(real)}", real[:, :20], real[:, 20:]))
        print(speeds(f"KITTI train vehicle windows, moving {len(moving)}", moving[:, :20], moving[:, 20:]))
        for v in (0.0, FIT_MIN_SPEED):
            chain = fit_chain([t.xy for t in tracks], min_speed=v, clusters=args.clusters)
            got = list(generate_samples(GeneratorConfig(), chain, args.seed, 0, args.generate))
            past, fut = np.stack([s.past for s in got]), np.stack([s.futures[0] for s in got])
            print(speeds(f"generated, chain --min-speed {v:g}, {args.generate} samples", past, fut))


if __name__ == "__main__":
    main()
