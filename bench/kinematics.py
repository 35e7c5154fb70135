"""Do chain trajectories move like real ones? The motion statistics of `synthtraj compare`, chain by chain.

Compares the KITTI train windows (60 points, 10 Hz: the 20 + 40 point samples, every window of every track,
none zeroed) with as many 60-point trajectories sampled from chains fitted on the same split (ChainConfig's
defaults: C = 80, seed 0) of order 1 and order 2, on every class and on vehicles only (Car, Van, Truck), one
with K-means on unscaled offsets (metres and degrees mixed, the alternative to `ChainConfig.standardize`), one
with the paper's C = 40 (0.5.0's default), and the embedded default chain. The statistics, their
definitions and W1 are synthtraj.reports.compare's (`measure_tracks`, `report`); the reference row is
compare's too: the same distance between two halves of the real windows, split by drive.
Prints the tables and writes them as markdown (default docs/kinematics.md).

    python bench/kinematics.py [KITTI_DIR] [--out docs/kinematics.md] [--seed 0]

This measures the chain alone (no maps, one future); `synthtraj compare kitti-train/ shards/` measures what
`generate` makes of it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from synthtraj.generator.chain import ChainConfig, MarkovChain, default_chain
from synthtraj.geometry import FUTURE_LEN, PAST_LEN
from synthtraj.reports import compare
from synthtraj.sources import kitti
from synthtraj.store.files import write_atomic

WINDOW = PAST_LEN + FUTURE_LEN  # 60 points = 6 s
MOTION = [s for s in compare.STATISTICS if s.group == "motion"]


def real_windows(root: Path, classes: tuple[str, ...] | None = None) -> tuple[np.ndarray, list[str]]:
    """(B, 60, 2) metres: every train window in its world frame (the statistics do not depend on the frame),
    and each window's drive."""
    tracks = kitti.load_tracks(root, "train", classes)
    wins = [(t.xy[s : s + WINDOW], t.video) for t in tracks for s in range(kitti.window_count(len(t.xy)))]
    return np.stack([w for w, _ in wins]), [v for _, v in wins]


def _cell(e: dict, ref: bool = False) -> str:
    u = e["unit"]
    if e["kind"] == "share":
        v = e["reference_difference"] if ref else e["synthetic"]
        return compare.fmt(v, u) if ref else f"{compare.fmt(v, u)} ({e['difference']:+.3f})"
    if ref:
        return compare.fmt(e["reference_w1"], u)
    return f"{compare.fmt_summary(e['synthetic'], u)} · {compare.fmt(e['w1'], u)}"


def table(ref_name: str, real: np.ndarray, drives: list[str], chains: dict[str, MarkovChain],
          seed: int) -> str:
    """Markdown table: the real windows, the real-vs-real reference, then each chain's trajectories."""
    cfg = compare.CompareConfig()
    ref = compare.measure_tracks(real, drives, cfg)
    head = "| source | " + " | ".join(f"{s.title} {s.unit}" for s in MOTION) + " |"
    lines = [head, "|" + "---|" * (len(MOTION) + 1)]
    rows = []
    for name, chain in chains.items():
        t0 = time.perf_counter()
        xy = chain.sample(len(real), WINDOW - 1, np.random.default_rng(seed))
        rep = compare.report(ref, compare.measure_tracks(xy, [""] * len(xy), cfg), cfg)
        print(f"sampling {len(real)} x {WINDOW} points + statistics, chain {name}: "
              f"{time.perf_counter() - t0:.2f} s", file=sys.stderr)
        rows.append(f"| chain {name} | " + " | ".join(_cell(e) for e in rep["statistics"]) + " |")
    real_cells = [compare.fmt_summary(e["real"], e["unit"]) if e["kind"] == "distribution"
                  else compare.fmt(e["real"], e["unit"]) for e in rep["statistics"]]
    lines.append(f"| {ref_name}, {len(real)} windows | " + " | ".join(real_cells) + " |")
    lines.append(f"| reference: real vs real, drive halves {rep['reference']['samples']} | "
                 + " | ".join(_cell(e, ref=True) for e in rep["statistics"]) + " |")
    return "\n".join(lines + rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kitti", nargs="?", default=os.environ.get("SYNTHTRAJ_KITTI"),
                    help="MANTRA-format KITTI folder (default: $SYNTHTRAJ_KITTI)")
    ap.add_argument("--out", default="docs/kinematics.md")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.kitti is None:
        ap.error("name the KITTI folder or set SYNTHTRAJ_KITTI")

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
    paper_c = "N=2, vehicles, C=40 (the paper's)"
    chains[paper_c] = MarkovChain.fit(fits["vehicles"], ChainConfig(clusters=40, seed=0))
    chains["default chain (embedded)"] = default_chain()

    every = table("KITTI train, every class", *real_windows(root), chains, args.seed)
    print(every)
    pick = {k: chains[k] for k in ("N=2, all classes", "N=2, vehicles", paper_c)}
    veh = table("KITTI train, vehicles", *real_windows(root, kitti.VEHICLES), pick, args.seed)
    print(veh)

    md = (
        "# Kinematics of chain trajectories vs KITTI\n\n"
        f"Generated by `python bench/kinematics.py` (seed {args.seed}). Real 6 s windows (60 points, 10 Hz) "
        "of the KITTI train split against as many 60-point trajectories sampled from chains fitted on the "
        "same split (C = 80, the default, unless a row says C = 40; seed 0). The statistics are the motion "
        "statistics of `synthtraj compare` (definitions in `synthtraj/reports/compare.py` and the README): "
        "for distributions, the chain's median [p5, p95] · "
        "Wasserstein-1 distance to the KITTI windows, in the unit of the column; for shares, the chain's "
        "value (its difference to KITTI's). The reference row is the same distance between two halves of the "
        "KITTI windows, split by drive: a chain at or below it is as close to KITTI as KITTI is to "
        "itself.\n\n"
        "## Against every train window (the split the predictor uses)\n\n"
        f"{every}\n\n"
        "## Against the vehicle windows (Car, Van, Truck)\n\n"
        f"{veh}\n\n"
        "The embedded default chain is the one `synthtraj generate` uses; docs/experiments.md says how it is "
        "fitted and why. Real accelerations and yaw rates are noisy too: KITTI's tracks come from a tracker, "
        "and the chain re-orders their real steps.\n"
    )
    out = Path(args.out)
    write_atomic(out, md)
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
