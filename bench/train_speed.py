"""Training throughput of the paper-size predictor on this machine, next to its arithmetic limit.

python bench/train_speed.py [--shards /tmp/kitti-train] [--eval-shards /tmp/kitti-test] [--batch-size 64]

Prints, measured side by side in one run:
  - matmul rate (fp32 and bf16) at the decoder's GEMM shape and at a large square shape, GFLOP/s;
  - FLOPs per training sample (3 × the forward count of `predictor.model.count_flops`) and the samples/s
    limit that the matmul rate allows;
  - samples/s of one optimiser step (model + multimodality loss + Adam) on an in-memory batch for
    (a) a naive MANTRA-style decoder (one Python-level GRU call per step and per future, nn.GRU dropout,
        int64 one-hot), (b) this package's model in fp32, (c) the same under bf16 autocast, (c1) the same on
        one thread; timed round-robin (median and best step), so that other load on the cores hits all alike;
  - with --shards: the full loop through the DataLoader over real shards; with --eval-shards: seconds to
    evaluate every test sample.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from predictor.cli import cpu_has_amx
from predictor.data import ShardDataset, collate
from predictor.evaluate import evaluate_model
from predictor.losses import multimodality_loss
from predictor.model import ModelConfig, Predictor, count_flops


def matmul_rate(m: int, k: int, n: int, dtype: torch.dtype, windows: int = 7) -> float:
    """GFLOP/s of (m, k) @ (k, n) in dtype: the best of several 0.2 s windows (robust to other load)."""
    a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
    for _ in range(3):
        a @ b
    best = 0.0
    for _ in range(windows):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 0.2:
            a @ b
            reps += 1
        best = max(best, 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9)
    return best


class NaivePredictor(Predictor):
    """The same model, decoded MANTRA-style: each future and each of the 40 steps is one nn.GRU call whose
    output is fed back as the next input; dropout inside nn.GRU; the map one-hot built with F.one_hot."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        w = cfg.width
        self.naive_decoder = nn.GRU(w, w, cfg.decoder_layers, dropout=cfg.dropout)

    def forward(self, past: torch.Tensor, crops: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        b, n, s, _ = crops.shape
        x = F.one_hot(crops.long().reshape(b * n, s, s), cfg.classes).permute(0, 3, 1, 2).float()
        ctx = self.context.blend(self.context.fc(self.context.cnn(x).flatten(1)).reshape(b, -1))
        p = self.traj(past)
        h, futures = ctx, []
        for _ in range(cfg.k):
            h = self.controller(p, h)
            z = self.code(torch.cat([p, torch.sigmoid(self.attend(h)) * ctx], dim=-1))
            state = z.unsqueeze(0).repeat(cfg.decoder_layers, 1, 1).contiguous()
            inp, pos, steps = z.unsqueeze(0), torch.zeros(b, 2), []
            for _ in range(cfg.future_len):
                out, state = self.naive_decoder(inp, state)
                pos = pos + self.out(out[0])
                steps.append(pos)
                inp = out
            futures.append(torch.stack(steps, dim=1))
        return torch.stack(futures, dim=1)


def train_step(model: nn.Module, opt: torch.optim.Optimizer, batch: dict, bf16: bool) -> None:
    """One forward + multimodality loss + backward + Adam step on a collated batch."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        pred = model(batch["past"], batch["crops"])
    loss = multimodality_loss(pred.float(), batch["futures"], batch["mask"])
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def make_step(model: nn.Module, batch: dict, bf16: bool):
    """`train_step` on one in-memory batch, as a closure."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    model.train()
    return lambda: train_step(model, opt, batch, bf16)


def side_by_side(steps: dict, rounds: int) -> dict[str, list[float]]:
    """Seconds per step of every variant, measured round-robin so that other load hits all alike."""
    for fn, _ in steps.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        for name, (fn, threads) in steps.items():
            torch.set_num_threads(threads)
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def random_batch(b: int, cfg: ModelConfig) -> dict:
    g = torch.Generator().manual_seed(0)
    return {"past": torch.randn(b, 20, 2, generator=g).cumsum(1),
            "crops": torch.randint(0, 3, (b, 3, cfg.crop, cfg.crop), generator=g, dtype=torch.uint8),
            "futures": torch.randn(b, 5, 40, 2, generator=g).cumsum(2),
            "mask": torch.arange(5)[None].expand(b, 5) < torch.randint(1, 6, (b, 1), generator=g)}


def loader_rate(ds: ShardDataset, cfg: ModelConfig, b: int, bf16: bool, steps: int, workers: int) -> float:
    """Samples/s of the real training loop: DataLoader over shards -> model -> loss -> Adam."""
    torch.manual_seed(0)
    model = Predictor(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    loader = torch.utils.data.DataLoader(ds, batch_size=b, shuffle=True, drop_last=True, num_workers=workers,
                                         collate_fn=collate)
    seen, t0 = 0, None
    for j, batch in enumerate(loader):
        if j == 1:  # the first batch pays worker start-up
            seen, t0 = 0, time.perf_counter()
        train_step(model, opt, batch, bf16)
        seen += len(batch["past"])
        if j == steps:
            break
    return seen / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=8, help="timed steps per variant")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--shards", help="train shards for the full-loop measurement")
    ap.add_argument("--eval-shards", help="test shards for the evaluation time")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, b = ModelConfig(), args.batch_size
    amx = cpu_has_amx()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
          f"AMX bf16: {amx}, load average {os.getloadavg()[0]:.2f}")
    limits = arithmetic_limits(cfg, b)
    naive = print_steps(cfg, b, args.threads, args.rounds, limits)
    if args.shards:
        ds = ShardDataset(args.shards, cfg)
        full = loader_rate(ds, cfg, b, amx, steps=30, workers=args.workers)
        print(f"  (d) full loop over {args.shards} ({args.workers} worker, {'bf16' if amx else 'fp32'})"
              f"  {full:9.1f}   {full / naive:7.2f}")
    if args.eval_shards:
        print_evaluation(args.eval_shards, cfg, amx, args.workers)
    print(f"load average at the end {os.getloadavg()[0]:.2f} "
          "(other processes on these cores lower every figure)")


def arithmetic_limits(cfg: ModelConfig, b: int) -> dict[str, float]:
    """Print the machine's matmul rates and the model's FLOPs; the training samples/s each dtype's rate
    allows."""
    w = cfg.width
    rates = {}  # the machine's matmul rate (large GEMM): the arithmetic limit
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        small = matmul_rate(b * cfg.k, w, 3 * w, dtype)
        rates[name] = matmul_rate(4096, 1024, 1024, dtype)
        print(f"matmul {name}: {rates[name]:7.0f} GFLOP/s at 4096x1024 @ 1024x1024, "
              f"{small:7.0f} at the decoder's GEMM ({b * cfg.k}x{w} @ {w}x{3 * w})")
    fwd = count_flops(cfg)
    per_sample = 3 * fwd
    print(f"model: width {w}, {sum(p.numel() for p in Predictor(cfg).parameters()) / 1e6:.2f}M params, "
          f"{fwd / 1e9:.3f} GFLOP forward, {per_sample / 1e9:.2f} GFLOP per training sample (3x forward)")
    return {k: v * 1e9 / per_sample for k, v in rates.items()}


def print_steps(cfg: ModelConfig, b: int, t: int, rounds: int, limits: dict[str, float]) -> float:
    """Time the training-step variants side by side on one in-memory batch and print the table; the naive
    decoder's median samples/s."""
    batch = random_batch(b, cfg)
    variants = {}
    for name, cls, bf16, threads in (("(a) naive MANTRA-style decoder, fp32", NaivePredictor, False, t),
                                     ("(b) predictor.model, fp32", Predictor, False, t),
                                     ("(c) predictor.model, bf16 autocast", Predictor, True, t),
                                     ("(c1) the same, 1 thread", Predictor, True, 1)):
        torch.manual_seed(0)
        variants[name] = (make_step(cls(cfg), batch, bf16), threads)
    times = side_by_side(variants, rounds)
    torch.set_num_threads(t)
    naive = b / np.median(times["(a) naive MANTRA-style decoder, fp32"])
    print(f"\ntraining step, batch {b}, in-memory data, {rounds} rounds round-robin")
    print(f"{'':44}{'median':>9}{'best':>9}  samples/s   x naive (median)   % of matmul limit (median)")
    for name, ts in times.items():
        med, best = b / np.median(ts), b / np.min(ts)
        lim = limits["bf16" if "bf16" in name or "(c1)" in name else "fp32"]
        print(f"  {name:<42}{med:9.1f}{best:9.1f}{'':13}{med / naive:6.2f}{'':14}{100 * med / lim:5.1f}% of "
              f"{lim:.0f}")
    return naive


def print_evaluation(shards: str, cfg: ModelConfig, amx: bool, workers: int) -> None:
    """Time an untrained model's evaluation over the test shards."""
    ds = ShardDataset(shards, cfg)
    torch.manual_seed(0)
    model = Predictor(cfg)
    t0 = time.perf_counter()
    m = evaluate_model(model, ds, batch_size=256, bf16=amx, workers=workers)
    dt = time.perf_counter() - t0
    print(f"\nevaluation of {m['n']} samples ({shards}): {dt:.1f} s ({m['n'] / dt:.0f} samples/s)")


if __name__ == "__main__":
    main()
