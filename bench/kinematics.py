"""Do chain trajectories move like real ones? Speed, acceleration and yaw rate of 6 s trajectories.

Compares the KITTI train windows (60 points, 10 Hz: the 20 + 40 point samples) with as many 60-point
trajectories sampled from chains fitted on the same split (C = 40, seed 0) of order 1 and order 2, on every
class and on vehicles only (Car, Van, Truck), one with K-means on unscaled offsets (metres and degrees mixed,
the alternative to `ChainConfig.standardize`), and the embedded default chain. Prints a table and writes it as
markdown (default docs/kinematics.md).

    python bench/kinematics.py [KITTI_DIR] [--out docs/kinematics.md] [--seed 0]

Quantities, per step of every trajectory: speed |p[t+1] - p[t]| * 10 (m/s); acceleration = difference of
consecutive speeds * 10 (m/s^2); yaw rate = wrapped heading change between consecutive steps * 10 (deg/s),
only where both steps are faster than 2 m/s (the heading of a still vehicle is tracking noise); net turn =
|heading of the last step faster than 2 m/s - heading of the first| per trajectory; stop-and-go = share of
those trajectories with a step slower than 0.5 m/s between the two (still phases carry heading noise).
Distance: Wasserstein-1 between the real and the sampled distribution, in the unit of the quantity, from
2000 quantiles of each (W1 = integral over q of |F^-1(q) - G^-1(q)|); scipy is not needed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from synthtraj import kitti
from synthtraj.chain import ChainConfig, MarkovChain, default_chain
from synthtraj.files import write_atomic
from synthtraj.geometry import FPS, FUTURE_LEN, PAST_LEN

WINDOW = PAST_LEN + FUTURE_LEN  # 60 points = 6 s
MOVING = 2.0  # m/s: yaw rate only where both steps are at least this fast
STILL = 0.5  # m/s: slower steps count as stopped


def kinematics(xy: np.ndarray) -> dict[str, np.ndarray]:
    """(B, T, 2) metres at 10 Hz -> flat samples of speed (m/s), acceleration (m/s^2), yaw rate (deg/s),
    net turn (deg, per trajectory) and stop-and-go (0/1 per trajectory)."""
    d = np.diff(xy, axis=1)  # (B, T-1, 2)
    speed = np.linalg.norm(d, axis=-1) * FPS  # (B, T-1)
    accel = np.diff(speed, axis=1) * FPS  # (B, T-2)
    h = np.arctan2(d[..., 1], d[..., 0])
    yaw = np.rad2deg(np.angle(np.exp(1j * np.diff(h, axis=1)))) * FPS  # (B, T-2), wrapped
    moving = speed >= MOVING  # (B, T-1)
    both = moving[:, 1:] & moving[:, :-1]
    # Net turn: heading of the last moving step minus that of the first, for trajectories that move twice.
    steps = np.arange(speed.shape[1])
    first = np.where(moving, steps, speed.shape[1]).min(1)
    last = np.where(moving, steps, -1).max(1)
    ok = last > first
    rows = np.flatnonzero(ok)
    turn = np.abs(np.rad2deg(np.angle(np.exp(1j * (h[rows, last[ok]] - h[rows, first[ok]])))))
    # Stop-and-go: a still step (< 0.5 m/s) between two moving ones.
    inside = (steps[None] > first[:, None]) & (steps[None] < last[:, None])
    stop_go = ((speed < STILL) & inside).any(1)[ok].astype(np.float64)
    return {
        "speed": speed.ravel(),
        "accel": accel.ravel(),
        "yaw": yaw[both],
        "turn": turn,
        "stop_go": stop_go,
    }


def w1(a: np.ndarray, b: np.ndarray, n: int = 2000) -> float:
    """Wasserstein-1 distance of two 1-D samples from n matched quantiles."""
    q = (np.arange(n) + 0.5) / n
    return float(np.mean(np.abs(np.quantile(a, q) - np.quantile(b, q))))


def real_windows(root: Path, classes: tuple[str, ...] | None = None) -> np.ndarray:
    """(B, 60, 2) metres: every train window in its world frame (kinematics do not depend on the frame)."""
    tracks = kitti.load_tracks(root, "train", classes)
    return np.stack([t.xy[s : s + WINDOW] for t in tracks for s in range(kitti.window_count(len(t.xy)))])


COLUMNS = [  # (key, title, unit)
    ("speed", "speed", "m/s"),
    ("accel", "acceleration", "m/s²"),
    ("yaw", "yaw rate (> 2 m/s)", "°/s"),
    ("turn", "net turn over 6 s", "°"),
]


def stats(x: np.ndarray) -> str:
    return f"{np.median(x):.2f} [{np.percentile(x, 5):.2f}, {np.percentile(x, 95):.2f}]"


def table(ref_name: str, real: np.ndarray, chains: dict[str, MarkovChain], seed: int) -> str:
    """Markdown table: the real windows, then as many trajectories sampled from each chain, with W1s."""
    ref = kinematics(real)
    head = "| source | " + " | ".join(f"{t} {u}: median [p5, p95] | W1" for _, t, u in COLUMNS)
    lines = [head + " | stop-and-go |", "|" + "---|" * (2 * len(COLUMNS) + 2)]
    cells = " | ".join(f"{stats(ref[k])} | –" for k, _, _ in COLUMNS)
    lines.append(f"| {ref_name}, {len(real)} windows | {cells} | {100 * ref['stop_go'].mean():.1f} % |")
    for name, chain in chains.items():
        t0 = time.perf_counter()
        k = kinematics(chain.sample(len(real), WINDOW - 1, np.random.default_rng(seed)))
        dt = time.perf_counter() - t0
        print(
            f"sampling {len(real)} x {WINDOW} points + kinematics, chain {name}: {dt:.2f} s", file=sys.stderr
        )
        cells = " | ".join(f"{stats(k[q])} | {w1(ref[q], k[q]):.3f}" for q, _, _ in COLUMNS)
        lines.append(f"| chain {name} | {cells} | {100 * k['stop_go'].mean():.1f} % |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kitti", nargs="?", default=os.environ.get("SYNTHTRAJ_KITTI", "../shared/data/kitti"))
    ap.add_argument("--out", default="docs/kinematics.md")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    root = Path(args.kitti)
    tracks = kitti.load_tracks(root, "train")
    fits = {
        "all classes": [t.xy for t in tracks],
        "vehicles": [t.xy for t in tracks if t.cls in kitti.VEHICLES],
    }
    chains = {}
    for label, xy in fits.items():
        for order in (1, 2):
            t0 = time.perf_counter()
            chains[f"N={order}, {label}"] = MarkovChain.fit(xy, ChainConfig(order=order, seed=0))
            print(f"fit N={order} {label}: {time.perf_counter() - t0:.2f} s", file=sys.stderr)
    chains["N=2, all classes, K-means on unscaled (rho, theta)"] = MarkovChain.fit(
        fits["all classes"], ChainConfig(order=2, seed=0, standardize=False)
    )
    chains["default chain (embedded: N=2, vehicles)"] = default_chain()

    every = table("KITTI train, every class", real_windows(root), chains, args.seed)
    print(every)
    pick = {k: chains[k] for k in ("N=2, all classes", "N=2, vehicles")}
    veh = table("KITTI train, vehicles", real_windows(root, kitti.VEHICLES), pick, args.seed)
    print(veh)

    md = (
        "# Kinematics of chain trajectories vs KITTI\n\n"
        f"Generated by `python bench/kinematics.py` (seed {args.seed}). Real 6 s windows (60 points, 10 Hz) of "
        "the KITTI train split against as many 60-point trajectories sampled from chains fitted on the same "
        "split (C = 40, seed 0). W1 = Wasserstein-1 distance to the KITTI distribution, in the unit of the "
        "column; lower is closer. Yaw rate only where both steps are faster than 2 m/s; net turn = heading "
        "change between the first and the last step faster than 2 m/s of a trajectory; stop-and-go = share of "
        "those trajectories with a step slower than 0.5 m/s in between.\n\n"
        "## Against every train window (the split the predictor uses)\n\n"
        f"{every}\n\n"
        "## Against the vehicle windows (Car, Van, Truck)\n\n"
        f"{veh}\n\n"
        "The embedded default chain is fitted on vehicles with K-means on standardised (rho, theta) "
        "(`ChainConfig.standardize`); data/README.md records why. Real accelerations and yaw rates are noisy "
        "too: KITTI's tracks come from a tracker, and the chain re-orders their real steps.\n"
    )
    out = Path(args.out)
    write_atomic(out, md)
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
