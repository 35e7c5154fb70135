"""Training speed of the predictor at the experiment budgets' settings, to size a budget for a small machine.

python bench/budget_speed.py --shards kitti-train/ [--widths 128 256] [--seconds 40] [--batch-size 32]

For each width: optimiser steps (model, multimodality loss with leftover none, mirror, Adam, gradient clip)
over the real DataLoader path (workers 0, one torch thread) for --seconds of wall time. Prints samples per
wall second and per CPU second of this process: on a shared machine the CPU-second figure is what one free
core gives (the wall figure is that times the share of a core this process got). Prints the load average.
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from torch.utils.data import DataLoader

from predictor.data import ShardDataset, collate, mirror
from predictor.losses import loss_fn
from predictor.model import ModelConfig, Predictor


def measure(shards: str, width: int, seconds: float, batch_size: int) -> tuple[int, float, float]:
    """(samples, wall s, CPU s) of training steps at `width` for about `seconds` of wall time."""
    torch.manual_seed(0)
    cfg = ModelConfig(width=width)
    loader = DataLoader(ShardDataset(shards, cfg), batch_size=batch_size, shuffle=True, drop_last=True,
                        collate_fn=collate)
    model = Predictor(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    criterion = loss_fn("multimodality", "none")
    g = torch.Generator().manual_seed(0)
    samples, started = 0, False
    for batch in loader:
        flip = torch.rand(batch_size, generator=g) < 0.5
        past, crops, futures = mirror(batch["past"], batch["crops"], batch["futures"], flip)
        loss = criterion(model(past, crops), futures, batch["mask"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if not started:  # the first step (allocations, warm-up) is not timed
            t0, c0, started = time.perf_counter(), time.process_time(), True
            continue
        samples += batch_size
        if time.perf_counter() - t0 > seconds:
            break
    return samples, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--widths", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for w in args.widths:
        n, wall, cpu = measure(args.shards, w, args.seconds, args.batch_size)
        print(f"width {w}: {n} samples in {wall:.1f} s wall / {cpu:.1f} s CPU: "
              f"{n / wall:.1f} samples/s wall, {n / cpu:.1f} per CPU second; load average "
              f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
