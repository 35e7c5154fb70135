"""Generator and chain variants against real data, side by side: the realism figures behind
docs/experiments.md (what each motion stage does, the futures, the fitted maps against the paper's) and the
chain variants.

    python bench/realism.py REAL_SHARDS [--kitti KITTI_DIR] [--n 16000] [--seed 0] [--only NAME ...]

REAL_SHARDS is a `synthtraj convert --split train --protocol clean` folder. Each variant generates --n samples
(seed --seed) into a temporary folder and is measured by `synthtraj compare` against REAL_SHARDS (every
future); the chain variants are refitted on KITTI train (--kitti, default $SYNTHTRAJ_KITTI) with the embedded
chain's recipe and only the named setting changed. Prints one row per variant: the W1 (or difference) of each
statistic, and the real-vs-real reference.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from synthtraj.generator.chain import MarkovChain, default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.samples import CONTINUATIONS, GeneratorConfig
from synthtraj.reports import compare
from synthtraj.sources import kitti

ROWS = ["speed", "acceleration", "yaw_rate", "net_turn", "turn_persistence", "stop_and_go", "slow_past",
        "road_share", "road_width", "hole_share_0_30", "hole_share_30_60", "hole_share_60_90", "other_road"]
# name: (generator overrides, chain: None = embedded, else (mirror, smooth))
VARIANTS = {
    "default": ({}, None),
    "0.8.0's futures (continuations, --fork-share 0)": (CONTINUATIONS, None),
    "no speed matching (--no-match-speeds)": ({"match_speeds": False}, None),
    "no pull-away (--no-pull-away)": ({"pull_away": False}, None),
    "0.6.0's generator (speed matching, pull-away off, continuations, paper maps)": (
        {"match_speeds": False, "pull_away": False, "maps": "paper", **CONTINUATIONS}, None),
    "paper maps (--maps paper)": ({"maps": "paper"}, None),
    "chain mirrored": ({}, (True, 9)),
    "chain mirrored, smooth 3": ({}, (True, 3)),
}


def fit_variant(root: Path, mirror: bool, smooth: int) -> MarkovChain:
    """The embedded chain's recipe (split, classes, config) refitted with `smooth`, on the tracks and, with
    `mirror`, their mirror images (x -> -x: as many left as right turns)."""
    base = default_chain()
    prov = base.meta.get("provenance", {})
    tracks = [t.xy for t in kitti.load_tracks(root, prov.get("split", "train"),
                                              kitti.resolve_classes(prov.get("classes", "vehicles")))]
    if mirror:
        tracks += [xy * np.array([-1.0, 1.0]) for xy in tracks]
    return MarkovChain.fit(tracks, replace(base.config, smooth=smooth), kitti.source_hashes(root),
                           {**prov, "mirror": str(mirror).lower()})


def row(rep: dict) -> dict[str, float | None]:
    """Each statistic's W1 or difference; for a share real data lacks (other_road), the synthetic share."""
    by = {e["name"]: e for e in rep["statistics"]}
    out = {k: by[k].get("w1", by[k].get("difference")) for k in ROWS if k in by}
    return {k: by[k]["synthetic"] if v is None and isinstance(by[k].get("synthetic"), float) else v
            for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("real", type=Path)
    ap.add_argument("--kitti", type=Path, default=os.environ.get("SYNTHTRAJ_KITTI"))
    ap.add_argument("--n", type=int, default=16000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    cfg = compare.CompareConfig()
    real = compare.measure_dir(args.real, cfg, None)
    tmp = Path(tempfile.mkdtemp(prefix="synthtraj-realism-"))
    print("| variant | " + " | ".join(ROWS) + " |")
    print("|---|" + "---|" * len(ROWS))
    try:
        ref = None
        for name in [v for v in VARIANTS if v in args.only]:
            overrides, chain_spec = VARIANTS[name]
            if chain_spec is not None and args.kitti is None:
                print(f"| {name} | skipped: no --kitti / SYNTHTRAJ_KITTI |")
                continue
            t = time.perf_counter()
            chain = default_chain() if chain_spec is None else fit_variant(args.kitti, *chain_spec)
            out = tmp / name.replace(" ", "_").replace(",", "")
            generate_dataset(out, args.n, replace(GeneratorConfig(), **overrides), chain, seed=args.seed)
            syn = compare.measure_dir(out, cfg, None)
            rep = compare.report(real, syn, cfg, str(args.real), str(out))
            ref = ref or {e["name"]: e.get("reference_w1", e.get("reference_difference"))
                          for e in rep["statistics"]}
            print(f"| {name} | " + " | ".join(f"{v:.3f}" if v is not None else "–" for v in row(rep).values())
                  + f" | ({time.perf_counter() - t:.0f} s)")
            shutil.rmtree(out, ignore_errors=True)
        if ref:
            cells = (f"{ref[k]:.3f}" if ref.get(k) is not None else "–" for k in ROWS)
            print("| real halves (reference) | " + " | ".join(cells) + " |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
