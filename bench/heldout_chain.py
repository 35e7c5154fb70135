"""A chain fitted on KITTI train without its validation drives, for compare's sound memorisation guard.

python bench/heldout_chain.py $SYNTHTRAJ_KITTI -o heldout-chain.npz [--val-drives 9,13,28]

Fits the default recipe (ChainConfig defaults, vehicles, map statistics) on KITTI train with --val-drives
left out, as `synthtraj fit-chain` does on all of train. Then the held-out drives are real data the chain
never saw:

    synthtraj convert $SYNTHTRAJ_KITTI -o fit/ --split train --val-drives 9,13,28 --protocol clean
    synthtraj convert $SYNTHTRAJ_KITTI -o val/ --split val --val-drives 9,13,28 --protocol clean
    synthtraj generate --chain heldout-chain.npz -o syn/ --n 16000
    synthtraj compare fit/ syn/ --held-out val/
"""

from __future__ import annotations

import argparse
import time

from synthtraj.generator.chain import ChainConfig, MarkovChain
from synthtraj.generator.mapfit import fit_kitti
from synthtraj.sources import kitti


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="MANTRA-format KITTI folder")
    ap.add_argument("-o", "--output", required=True, help="chain file to write (.npz)")
    ap.add_argument("--val-drives", default="9,13,28", help="train drives the chain does not see")
    args = ap.parse_args()
    held = tuple(int(d) for d in args.val_drives.split(","))
    t0 = time.perf_counter()
    tracks = kitti.load_tracks(args.root, "train", kitti.resolve_classes("vehicles"), val_drives=held)
    chain = MarkovChain.fit([t.xy for t in tracks], ChainConfig(), kitti.source_hashes(args.root),
                            {"split": "train", "classes": "vehicles", "val_drives": args.val_drives})
    chain = chain.with_maps(fit_kitti(args.root, "train", held))
    chain.save(args.output)
    print(f"{len(tracks)} tracks without drives {args.val_drives}: {chain.summary()['noise_windows']} noise "
          f"windows; {time.perf_counter() - t0:.1f} s; wrote {args.output}")


if __name__ == "__main__":
    main()
