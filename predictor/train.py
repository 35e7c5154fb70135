"""Train the predictor on shards; checkpoints last.pt (and best.pt, chosen on validation shards).

python -m predictor.train --shards kitti-train/ [--shards syn/ --mix balanced] --val-shards kitti-val/ \\
    [--eval-shards kitti-test/] --epochs 10 --loss multimodality -o runs/NAME/
torchrun --nproc_per_node=2 -m predictor.train ...   (the same, data-parallel: gloo on CPU, NCCL on GPU)

After every epoch the model is evaluated on `--val-shards` (best.pt: the lowest validation FDE@4s) and on
`--eval-shards` (reported only, never used for a choice). Without validation shards there is no best.pt, only
last.pt: pick a model on data you do not test on. Files in the output folder: metrics.jsonl (one JSON line
per epoch), last.pt, best.pt (flat dicts: model, optimizer, config, train_config, epoch, step, best_metric,
metric; see predictor.checkpoint). last.pt is also written every `--checkpoint-every` steps; `--resume`
continues from it, mid-epoch ones included, with the same batches, flips and dropout as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click
import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, Sampler

from predictor.checkpoint import load_checkpoint, save_checkpoint
from predictor.cli import Command, Progress, pick_device, set_threads, use_bf16
from predictor.data import (
    BalancedBatchSampler,
    ChunkShuffleSampler,
    ShardDataset,
    collate,
    mirror,
    speed_balance_weights,
    trajectories,
)
from predictor.errors import PredictorError
from predictor.evaluate import evaluate_model
from predictor.guards import cap_to_cpus, check_shard_sets, refuse_inside
from predictor.losses import COSTS, LEFTOVER, WEIGHTS, Loss, loss_fn
from predictor.model import PRIORS, ModelConfig, Predictor, fit_anchors, fit_linear_prior, fit_mlp_prior
from synthtraj.files import atomic_write
from synthtraj.options import MAX_THREADS, MAX_WORKERS, SEED32_MAX, Finite, InputPath, OutputDir, seed_type
from synthtraj.outdir import OutputLock

MAX_EPOCHS = 100_000  # documented maxima of the training options
MAX_STEPS = 10**9
MAX_BATCH = 65536
MAX_SAMPLES = 10**8
MAX_WIDTH = 4096
MAX_LR = 10.0
ANCHOR_SOURCES = ("all", "real")  # --anchor-source
PRIOR_FUTURES = ("first", "every")  # --prior-futures


@dataclass
class TrainConfig:
    """Training options (the CLI's flags). Optimiser settings are ours: the paper does not give them."""

    shards: list[str] = field(default_factory=list)  # training shard directories
    val_shards: list[str] = field(default_factory=list)  # evaluated after every epoch; best.pt by their FDE@4s
    eval_shards: list[str] = field(default_factory=list)  # evaluated after every epoch, reported only
    out: str = "runs/default"
    epochs: int = 10
    loss: str = Loss.multimodality.value
    mix: str = "none"  # "balanced": a fixed share of real samples in every batch, the rest synthetic
    real_share: float = 0.5  # --mix balanced: the real share of every batch (0.5: the paper's half and half)
    real_share_end: float | None = None  # --mix balanced: the share at the last step, linear from real_share (ours)
    syn_speed_balance: float = 0.0  # --mix balanced: draw synthetic samples by share(speed bin)^-this (ours; 0: uniform)
    init: str | None = None  # a checkpoint whose weights (anchors included) start a fresh run: fine-tuning
    order: str = "random"  # --mix none: "random" or "chunks" (chunk-aware shuffle: sequential read speed, but
    #   batches of neighbouring KITTI windows; see README "Training notes")
    synthetic: str = "none"  # "on-the-fly": fresh generated samples every epoch (predictor.stream)
    synthetic_per_epoch: int = 16000  # generated samples per epoch, all processes (paper: ≈16k synthetic)
    batch_size: int = 64  # per process
    lr: float = 1e-3  # Adam (ours)
    schedule: str = "cosine"  # "cosine": lr decays to 0 over the run (max_steps or epochs), "constant" (ours)
    grad_clip: float = 1.0  # max gradient norm (ours; 0: no clipping)
    seed: int = 0
    max_steps: int | None = None  # stop after this many optimiser steps in total (short runs)
    limit: int | None = None  # first N samples of each training directory
    eval_limit: int | None = None  # first N samples of each val and eval directory
    workers: int = 1  # DataLoader worker processes per training process
    device: str = "auto"
    precision: str = "auto"  # auto | bf16 | fp32 (autocast; weights and optimiser stay fp32)
    threads: int | None = None
    resume: bool = False
    single_future: bool = False  # train on the first ground truth only (the paper's MSE and Variety rows)
    mirror: bool = True  # left-right mirror half the training samples at random (ours)
    mirror_anchors: bool = True  # fit the anchors on the samples and their mirror images (ours, recipe 4)
    map_dropout: float = 0.0  # blank the map crops (all background) of this share of training samples (ours;
    #   1: a past-only network, the diagnostic of what the map gives)
    anchor_source: str = "all"  # fit the anchors on "all" training samples, or on the "real" ones where any (ours)
    prior_futures: str = "first"  # the mlp prior fitted on each sample's "first" future, or on "every" future
    #   (a synthetic sample's forks as further rows of its past; real samples have one) (ours)
    leftover: str = "none"  # multimodality: predictions left unmatched: "nearest" (paper) or "none" (ours)
    weighting: str = "sample"  # loss terms averaged per sample first (ours, since recipe 5), or over all
    #   (prediction, future) pairs of the batch ("pair", the paper's: a sample with F futures weighs F times)
    cost: str = "squared"  # a pair's cost: mean squared distance over the steps (the paper's), or "distance" (ours)
    checkpoint_every: int | None = None  # also write last.pt every N optimiser steps (mid-epoch, resumable)
    dump_rank_weights: bool = False  # write rank{r}.pt at the end (the distributed test compares them)

    def validate(self) -> None:
        if not self.shards and self.synthetic == "none":
            raise PredictorError("--shards: give at least one training shard directory (or --synthetic "
                                 "on-the-fly)")
        if self.order not in ("chunks", "random"):
            raise PredictorError(f"--order must be chunks or random, got {self.order!r}")
        if self.synthetic not in ("none", "on-the-fly"):
            raise PredictorError(f"--synthetic must be none or on-the-fly, got {self.synthetic!r}")
        if self.epochs < 1:
            raise PredictorError(f"--epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise PredictorError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.mix not in ("none", "balanced"):
            raise PredictorError(f"--mix must be none or balanced, got {self.mix!r}")
        if not (isinstance(self.real_share, (int, float)) and 0 < self.real_share < 1):
            raise PredictorError(f"--real-share must be in (0, 1), got {self.real_share}")
        if self.real_share_end is not None:
            if self.mix != "balanced":
                raise PredictorError("--real-share-end needs --mix balanced (it ramps the real share of a batch)")
            if not (isinstance(self.real_share_end, (int, float)) and 0 < self.real_share_end <= 1):
                raise PredictorError(f"--real-share-end must be in (0, 1], got {self.real_share_end}")
        if self.max_steps is not None and self.max_steps < 1:
            raise PredictorError(f"--max-steps must be >= 1, got {self.max_steps}")
        if self.schedule not in ("cosine", "constant"):
            raise PredictorError(f"--schedule must be cosine or constant, got {self.schedule!r}")
        if not (isinstance(self.lr, (int, float)) and 0 < self.lr <= MAX_LR):
            raise PredictorError(f"--lr must be in (0, {MAX_LR:g}], got {self.lr}")
        if not 0 <= self.seed <= SEED32_MAX:
            raise PredictorError(f"--seed must be in 0..{SEED32_MAX}, got {self.seed}")
        if not 0 <= self.workers <= MAX_WORKERS:
            raise PredictorError(f"--workers must be in 0..{MAX_WORKERS}, got {self.workers}")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise PredictorError(f"-o/--out {self.out}: exists and is not a folder")
        Loss(self.loss)
        if self.leftover not in LEFTOVER:
            raise PredictorError(f"--leftover must be one of {', '.join(LEFTOVER)}, got {self.leftover!r}")
        if self.prior_futures not in PRIOR_FUTURES:
            raise PredictorError(f"--prior-futures must be one of {', '.join(PRIOR_FUTURES)}, got "
                                 f"{self.prior_futures!r}")
        if self.anchor_source not in ANCHOR_SOURCES:
            raise PredictorError(f"--anchor-source must be one of {', '.join(ANCHOR_SOURCES)}, got "
                                 f"{self.anchor_source!r}")
        if self.weighting not in WEIGHTS:
            raise PredictorError(f"--weighting must be one of {', '.join(WEIGHTS)}, got {self.weighting!r}")
        if not (isinstance(self.grad_clip, (int, float)) and math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise PredictorError(f"--grad-clip must be a finite number >= 0, got {self.grad_clip}")
        if not (isinstance(self.syn_speed_balance, (int, float)) and 0 <= self.syn_speed_balance <= 1):
            raise PredictorError(f"--syn-speed-balance must be in [0, 1], got {self.syn_speed_balance}")
        if self.syn_speed_balance > 0 and (self.mix != "balanced" or self.synthetic != "none"):
            raise PredictorError("--syn-speed-balance needs --mix balanced over shard directories (it weighs "
                                 "the synthetic half of each batch)")
        if self.cost not in COSTS:
            raise PredictorError(f"--cost must be one of {', '.join(COSTS)}, got {self.cost!r}")
        if not (isinstance(self.map_dropout, (int, float)) and 0 <= self.map_dropout <= 1):
            raise PredictorError(f"--map-dropout must be in [0, 1], got {self.map_dropout}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise PredictorError(f"--checkpoint-every must be >= 1, got {self.checkpoint_every}")


def _write_metrics(path: Path, record: dict) -> None:
    """Rewrite metrics.jsonl atomically with `record` as its last line; lines of this and later epochs (left by
    a run that stopped before their checkpoint) are dropped, so every line has its checkpoint."""
    lines = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["epoch"] < record["epoch"]:
                    lines.append(line)
            except (ValueError, KeyError, TypeError):
                continue
    with atomic_write(path, "w") as f:
        f.write("".join(ln + "\n" for ln in [*lines, json.dumps(record)]))


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local world size) from torchrun's environment; (0, 1, 1) when run plainly."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))


def _anchor_trajectories(cfg: TrainConfig, model_cfg: ModelConfig, n: int = 20000,
                         every_future: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Past (N, 20, 2) and first future (N, 40, 2) of up to n training samples, metres, to fit the anchors on:
    evenly spread over the training shards (over their real samples only with `anchor_source` "real", where
    there are any), or the stream's first samples when training on-the-fly only; `every_future`: a row per
    future of those samples (data.trajectories)."""
    if cfg.shards:
        ds = ShardDataset(cfg.shards, model_cfg, limit=cfg.limit)
        real = np.flatnonzero(ds.real)
        pool = real if cfg.anchor_source == "real" and len(real) else np.arange(len(ds))
        return trajectories(ds, pool[np.unique(np.linspace(0, len(pool) - 1, min(n, len(pool))).astype(int))],
                            every_future)
    from predictor.stream import GeneratedSamples

    ds = GeneratedSamples(min(n, 2000), model_cfg, seed=cfg.seed)
    ds.prefetch(list(range(len(ds))))
    return trajectories(ds, every_future=every_future)


def train(cfg: TrainConfig, model_cfg: ModelConfig, log=print) -> dict:
    """Run training; returns the last epoch's record. Rank 0 writes the output folder."""
    cfg.validate()
    _check_paths(cfg)
    cfg.workers = cap_to_cpus(cfg.workers, "--workers")
    rank, world, local_world = _distributed()
    set_threads(cfg.threads, local_world)
    device = pick_device(cfg.device)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    created = not Path(cfg.out).exists()
    try:
        with OutputLock(cfg.out, "-o/--out") if rank == 0 else contextlib.nullcontext():
            return _train(cfg, model_cfg, rank, world, device, log)
    except Exception:
        out = Path(cfg.out)
        if rank == 0 and created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a run that failed before its first checkpoint leaves no empty folder
        raise
    finally:
        if world > 1:
            dist.destroy_process_group()


def _check_paths(cfg: TrainConfig) -> None:
    """PredictorError when the output folder is (inside) a shard set it reads, or --init is a file it writes."""
    refuse_inside(cfg.out, "-o/--out", {"--shards": cfg.shards, "--val-shards": cfg.val_shards,
                                        "--eval-shards": cfg.eval_shards})
    if cfg.init and Path(cfg.init).resolve() in {(Path(cfg.out) / n).resolve() for n in ("last.pt", "best.pt")}:
        raise PredictorError(f"--init {cfg.init}: a file this run writes (-o {cfg.out}); copy it elsewhere first")


def _diverged(step: int, what: str, pred: torch.Tensor, index: torch.Tensor, ds) -> PredictorError:
    """The error that stops a run whose loss or gradient is not finite: the step and the batch's samples
    (those with non-finite predictions where there are any; at most 5 named)."""
    bad = ~torch.isfinite(pred.detach().float()).flatten(1).all(1).cpu()
    picked = index[bad] if bad.any() else index
    names = [ds.name(int(i)) if hasattr(ds, "name") else f"item {int(i)}" for i in picked[:5]]
    more = f" and {len(picked) - 5} more" if len(picked) > 5 else ""
    return PredictorError(f"step {step}: the {what} is not finite (NaN or inf); batch samples {', '.join(names)}"
                          f"{more}; stopped, the last checkpoint is kept")


class SkipBatches(Sampler[list[int]]):
    """A batch sampler without its first `skip` batches of the current epoch (a mid-epoch resume), which are
    never loaded; `set_epoch` passes through. skip applies to one epoch: set it to 0 for the next."""

    def __init__(self, batches, skip: int = 0):
        self.batches, self.skip = batches, skip

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.batches, "set_epoch"):
            self.batches.set_epoch(epoch)
        else:
            self.batches.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.batches)  # the epoch's full length: progress and the schedule count skipped batches

    def __iter__(self):
        for j, b in enumerate(self.batches):
            if j >= self.skip:
                yield b


def run_steps(cfg: TrainConfig, epoch_batches: int) -> int | float:
    """Optimiser steps of the whole run: --epochs of `epoch_batches` each, or --max-steps if fewer."""
    return min(cfg.epochs * epoch_batches, cfg.max_steps or math.inf)


def build_loader(cfg: TrainConfig, model_cfg: ModelConfig, train_ds: ShardDataset | None, rank: int, world: int):
    """The training (sampler, loader) for cfg: balanced or shuffled batches over the shard directories, or
    the on-the-fly stream. sampler has `set_epoch` and `skip` (batches of the epoch not loaded);
    len(loader) is the batches of a whole epoch."""
    if cfg.synthetic == "on-the-fly":  # generated in the loader workers; --mix as over shard directories
        from predictor.stream import stream_loader

        stream, loader = stream_loader(cfg, model_cfg, train_ds, rank, world)
        if cfg.real_share_end is not None:  # validate(): only with --mix balanced
            stream.sampler.ramp_to(cfg.real_share_end, run_steps(cfg, stream.n_batches))
        return stream, loader
    if cfg.mix == "balanced":
        batches = BalancedBatchSampler(train_ds.real, cfg.batch_size, cfg.seed, rank, world, cfg.real_share)
        if cfg.real_share_end is not None:
            batches.ramp_to(cfg.real_share_end, run_steps(cfg, len(batches)))
        if cfg.syn_speed_balance > 0:
            past, _ = trajectories(train_ds, batches.syn_idx)
            batches.weigh_synthetic(speed_balance_weights(past, cfg.syn_speed_balance))
    else:
        if len(train_ds) < cfg.batch_size * world:
            raise PredictorError(f"--shards: {len(train_ds)} samples, fewer than one batch of "
                                 f"{cfg.batch_size} per process ({world} processes); lower --batch-size")
        if cfg.order == "chunks":
            order = ChunkShuffleSampler(train_ds.chunk_starts(), len(train_ds), seed=cfg.seed, rank=rank, world=world)
        else:
            order = DistributedSampler(train_ds, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed,
                                       drop_last=True)
        batches = BatchSampler(order, cfg.batch_size, drop_last=True)
    sampler = SkipBatches(batches)
    loader = DataLoader(train_ds, batch_sampler=sampler, num_workers=cfg.workers, collate_fn=collate,
                        persistent_workers=cfg.workers > 0)
    return sampler, loader


def _open_run(cfg: TrainConfig, model_cfg: ModelConfig, last: Path) -> dict | None:
    """The checkpoint to resume from (None for a fresh run); PredictorError for a run that cannot go on."""
    if not cfg.resume and last.exists():
        raise PredictorError(f"{last} exists: pass --resume to continue it, or choose another -o")
    if cfg.resume and not last.exists():
        raise PredictorError(f"--resume: {last} does not exist")
    if not cfg.resume:
        return None
    return _load_same_model(last, model_cfg, str(last))


def _load_same_model(path: Path | str, model_cfg: ModelConfig, name: str) -> dict:
    """Checkpoint `path`; PredictorError (naming it as `name`) if it holds another model config."""
    model, ckpt = load_checkpoint(path)
    saved = model.cfg.to_dict()  # keys newer than the checkpoint at their defaults (the behaviour it had)
    if saved != model_cfg.to_dict():
        diff = sorted(k for k, v in saved.items() if model_cfg.to_dict().get(k) != v)
        raise PredictorError(f"{name}: checkpoint of another model config (differs in {', '.join(diff)})")
    return ckpt


def _evaluate(record: dict, prefix: str, model: Predictor, ds: ShardDataset | None, device, bf16) -> float:
    """Evaluate on ds into record (prefix_ade_1s, ..., prefix_seconds); FDE@4s, or inf without ds."""
    if ds is None:
        return math.inf
    t = time.perf_counter()
    metrics = evaluate_model(model, ds, batch_size=256, device=device, bf16=bf16)
    record |= {f"{prefix}_{k}": v for k, v in metrics.items()}
    record[f"{prefix}_seconds"] = round(time.perf_counter() - t, 2)
    return metrics["fde_4s"]


def _train(cfg: TrainConfig, model_cfg: ModelConfig, rank: int, world: int, device: torch.device, log) -> dict:
    out = Path(cfg.out)
    main_rank = rank == 0
    last, best = out / "last.pt", out / "best.pt"
    ckpt = _open_run(cfg, model_cfg, last)
    check_shard_sets({"--shards": cfg.shards, "--val-shards": cfg.val_shards, "--eval-shards": cfg.eval_shards})
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = Predictor(model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start_epoch, skip, step, best_metric, partial, rng_after_iter = 0, 0, 0, math.inf, {}, None
    if ckpt is None and cfg.init:  # fine-tuning: the weights (and anchors) of another run, a fresh optimiser
        model.load_state_dict(_load_same_model(cfg.init, model_cfg, f"--init {cfg.init}")["model"])
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, best_metric = ckpt.get("step", 0), ckpt["best_metric"]
        if ckpt.get("batch") is not None:  # written mid-epoch: go on inside that epoch
            start_epoch, skip, partial = ckpt["epoch"], ckpt["batch"], ckpt.get("partial", {})
            rng_after_iter = ckpt.get("rng")  # the epoch's loader iterator had drawn its seed before it
        else:
            start_epoch = ckpt["epoch"] + 1
            if "rng" in ckpt:  # dropout (and loader seeds) continue as if never interrupted
                torch.set_rng_state(ckpt["rng"])
        if start_epoch >= cfg.epochs or (cfg.max_steps is not None and step >= cfg.max_steps):
            raise PredictorError(f"{last}: already trained {start_epoch} epochs ({step} steps); raise --epochs "
                                 "or --max-steps to continue")

    train_ds = ShardDataset(cfg.shards, model_cfg, limit=cfg.limit) if cfg.shards else None
    val_ds = ShardDataset(cfg.val_shards, model_cfg, limit=cfg.eval_limit) if cfg.val_shards else None
    eval_ds = ShardDataset(cfg.eval_shards, model_cfg, limit=cfg.eval_limit) if cfg.eval_shards else None
    sampler, loader = build_loader(cfg, model_cfg, train_ds, rank, world)
    if cfg.synthetic == "on-the-fly":
        train_ds = sampler
    if ckpt is None and (model_cfg.anchors or model_cfg.prior != "velocity") and not cfg.init:  # before DDP,
        past, fut = _anchor_trajectories(cfg, model_cfg,  # which broadcasts rank 0's buffers and weights
                                         every_future=model_cfg.prior == "mlp" and cfg.prior_futures == "every")
        linear = None
        if model_cfg.prior == "linear":
            linear = fit_linear_prior(past, fut, mirror=cfg.mirror)
            model.linear.copy_(torch.from_numpy(linear))
        elif model_cfg.prior == "mlp":
            fit_mlp_prior(model, past, fut, seed=cfg.seed, mirror=cfg.mirror)
        if model_cfg.anchors:
            try:
                anchors = fit_anchors(past, fut, model_cfg, seed=cfg.seed, mirror=cfg.mirror_anchors, linear=linear)
            except ValueError as e:
                raise PredictorError(f"--shards: {e} to fit the anchors on (more samples, or --no-anchors)") from None
            model.anchors.copy_(torch.from_numpy(anchors))
    net = DistributedDataParallel(model) if world > 1 else model
    bf16 = use_bf16(cfg.precision, device)
    criterion = loss_fn(cfg.loss, cfg.leftover, cfg.weighting, cfg.cost)
    if main_rank:
        out.mkdir(parents=True, exist_ok=True)
        n_params = sum(p.numel() for p in model.parameters())
        log(f"train {len(train_ds)} samples ({int(train_ds.real.sum())} real) from {', '.join(cfg.shards) or '-'}"
            f"{' + on-the-fly synthetic' if cfg.synthetic != 'none' else ''}; "
            f"val {len(val_ds) if val_ds else 0}; eval {len(eval_ds) if eval_ds else 0}; model "
            f"{n_params / 1e6:.2f}M params, width {model_cfg.width}; {world} process(es) x batch {cfg.batch_size}; "
            f"{device}, {'bf16 autocast' if bf16 else 'fp32'}, {torch.get_num_threads()} threads"
            f"{f'; resumed at epoch {start_epoch + 1}, step {step}' if ckpt is not None else ''}")

    def state(epoch: int, batch: int | None = None, **extra) -> dict:
        return {"model": model.state_dict(), "optimizer": opt.state_dict(), "config": model_cfg.to_dict(),
                "train_config": asdict(cfg), "epoch": epoch, "batch": batch, "step": step,
                "best_metric": best_metric, "metric": "val_fde_4s" if val_ds is not None else None,
                "rng": torch.get_rng_state(), **extra}

    record: dict = {}
    total_steps = run_steps(cfg, len(loader))
    for epoch in range(start_epoch, cfg.epochs):
        flips = torch.Generator().manual_seed((cfg.seed * 100_003 + epoch) * 1024 + rank)  # resumes alike
        blanks = torch.Generator().manual_seed(int(np.random.SeedSequence([cfg.seed, epoch, rank, 1]).generate_state(1)[0]))
        for _ in range(skip):  # the flips and blanked maps of the batches done before the resume
            if cfg.mirror:
                torch.rand(cfg.batch_size, generator=flips)
            if cfg.map_dropout > 0:
                torch.rand(cfg.batch_size, generator=blanks)
        sampler.set_epoch(epoch)
        sampler.skip = skip
        model.train()
        t0 = time.perf_counter() - partial.get("seconds", 0.0)
        seen, loss_sum, n_batches = partial.get("seen", 0), partial.get("loss_sum", 0.0), partial.get("batches", 0)
        bar = Progress(len(loader), f"epoch {epoch + 1}/{cfg.epochs}", main_rank)
        batches = iter(loader)
        if rng_after_iter is not None:
            torch.set_rng_state(rng_after_iter)
            rng_after_iter = None
        for j, batch in enumerate(batches, start=skip):
            past, crops = batch["past"].to(device), batch["crops"].to(device)
            futures, mask = batch["futures"].to(device), batch["mask"].to(device)
            if cfg.single_future:
                mask = mask & (torch.arange(mask.shape[1], device=device) == 0)
            if cfg.mirror:
                flip = torch.rand(len(past), generator=flips) < 0.5
                past, crops, futures = mirror(past, crops, futures, flip.to(device))
            if cfg.map_dropout > 0:  # these samples' maps say nothing: the past alone must carry them
                blank = torch.rand(len(past), generator=blanks) < cfg.map_dropout
                crops = torch.where(blank.to(device)[:, None, None, None], torch.zeros_like(crops), crops)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                pred = net(past, crops)
            loss = criterion(pred.float(), futures, mask)
            if not math.isfinite(loss_value := loss.item()):
                raise _diverged(step + 1, "loss", pred, batch["index"], train_ds)
            for g in opt.param_groups:  # from the step count alone, so a resumed run continues alike
                g["lr"] = cfg.lr * (0.5 + 0.5 * math.cos(math.pi * min(step / total_steps, 1.0))
                                    if cfg.schedule == "cosine" else 1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0 and not torch.isfinite(
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)):
                raise _diverged(step + 1, "gradient", pred, batch["index"], train_ds)
            opt.step()
            step += 1
            seen += len(past)
            loss_sum += loss_value
            n_batches += 1
            rate = seen * world / (time.perf_counter() - t0)
            bar.update(j + 1, f"loss {loss_sum / n_batches:.3f} {rate:.0f} samples/s")
            if cfg.max_steps is not None and step >= cfg.max_steps:
                break
            if (main_rank and cfg.checkpoint_every and step % cfg.checkpoint_every == 0
                    and j + 1 < len(loader)):
                partial = {"seen": seen, "loss_sum": loss_sum, "batches": n_batches,
                           "seconds": time.perf_counter() - t0}
                save_checkpoint(state(epoch, j + 1, partial=partial), last)
        skip, partial = 0, {}
        train_time = time.perf_counter() - t0
        record = {"epoch": epoch, "step": step, "train_loss": loss_sum / max(n_batches, 1), "loss": cfg.loss,
                  "train_samples": seen * world, "train_seconds": round(train_time, 2),
                  "samples_per_s": round(seen * world / train_time, 1)}
        if main_rank:
            metric = _evaluate(record, "val", model, val_ds, device, bf16)
            _evaluate(record, "eval", model, eval_ds, device, bf16)
            improved = metric < best_metric
            best_metric = min(best_metric, metric)
            record["best_metric"] = best_metric
            save_checkpoint(state(epoch), last)  # the checkpoint first: metrics.jsonl never lists an epoch
            if improved:                          # without it
                save_checkpoint(state(epoch), best)
            _write_metrics(out / "metrics.jsonl", record)
            shown = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in record.items()}
            log(json.dumps(shown))
        if world > 1:
            dist.barrier()
        if cfg.max_steps is not None and step >= cfg.max_steps:
            break
    if cfg.dump_rank_weights:
        save_checkpoint({k: v.cpu() for k, v in model.state_dict().items()}, out / f"rank{rank}.pt")
    return record


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--shards", multiple=True, type=InputPath(), help="Training shard directory "
              "(repeatable: real and synthetic).")
@click.option("--val-shards", multiple=True, type=InputPath(), help="Validation shards "
              "(e.g. from `synthtraj convert --split val`), evaluated every epoch; best.pt is the epoch with their "
              "lowest FDE@4s. Without them there is no best.pt (repeatable).")
@click.option("--eval-shards", multiple=True, type=InputPath(), help="Test shards, evaluated "
              "every epoch and reported in metrics.jsonl only: never used to pick a model (repeatable).")
@click.option("-o", "--out", required=True, type=OutputDir(), help="Run folder.")
@click.option("--epochs", default=10, show_default=True, type=click.IntRange(1, MAX_EPOCHS))
@click.option("--loss", type=click.Choice([m.value for m in Loss]), default="multimodality", show_default=True)
@click.option("--mix", type=click.Choice(["none", "balanced"]), default="none", show_default=True,
              help="balanced: every batch half real (any converted set: kitti, av2, ...), half synthetic.")
@click.option("--real-share", default=0.5, show_default=True, type=Finite(0, 1, min_open=True, max_open=True),
              help="--mix balanced: the share of real samples in every batch (0.5: half and half, the paper).")
@click.option("--real-share-end", type=Finite(0, 1, min_open=True),
              help="--mix balanced: a curriculum: the real share moves linearly from --real-share at the first "
              "step to this at the last (1: the run ends on real batches only).")
@click.option("--init", "init", type=InputPath(), help="Start from this checkpoint's weights (e.g. a run on "
              "synthetic data, to fine-tune on real): new optimiser and schedule; --resume goes on from OUT.")
@click.option("--order", type=click.Choice(["chunks", "random"]), default="random", show_default=True,
              help="--mix none: random: plain random access (a chunk decoded per sample); chunks shuffles the "
              "compressed chunks, then the samples within a few chunks (each chunk decoded once per epoch: "
              "~5x faster reads, but a batch holds neighbouring windows; it trained KITTI worse, see README).")
@click.option("--synthetic", type=click.Choice(["none", "on-the-fly"]), default="none", show_default=True,
              help="on-the-fly: add fresh synthetic samples every epoch, generated in the loader workers.")
@click.option("--synthetic-per-epoch", default=16000, show_default=True, type=click.IntRange(1, MAX_SAMPLES),
              help="--synthetic on-the-fly: generated samples per epoch (all processes).")
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(1, MAX_BATCH), help="Per process.")
@click.option("--lr", default=1e-3, show_default=True, type=Finite(0, MAX_LR, min_open=True))
@click.option("--schedule", type=click.Choice(["cosine", "constant"]), default="cosine", show_default=True,
              help="Learning rate: cosine decay to 0 over the run (--max-steps or --epochs), or constant.")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED32_MAX), help=f"0..{SEED32_MAX}.")
@click.option("--max-steps", type=click.IntRange(1, MAX_STEPS), help="Stop after this many optimiser steps.")
@click.option("--limit", type=click.IntRange(min=1), help="First N samples of each training directory.")
@click.option("--eval-limit", type=click.IntRange(min=1), help="First N samples of each val and eval directory.")
@click.option("--width", default=256, show_default=True, type=click.IntRange(4, MAX_WIDTH),
              help="Hidden size of every GRU and code; 256 = the paper, 64 = a quick CPU model.")
@click.option("--dropout", default=0.2, show_default=True, type=Finite(0, 0.95),
              help="Dropout between the decoder's GRU layers (0.2: the paper's).")
@click.option("--no-attention", is_flag=True, help="Ablation: the controller state is the code itself.")
@click.option("--no-velocity-prior", is_flag=True, help="Decode plain offsets, not residuals over the last "
              "observed step.")
@click.option("--velocity-points", default=2, show_default=True, type=click.IntRange(2, 20),
              help="The velocity prior: least-squares slope of the last N past points (2: the last step).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(0, MAX_WORKERS))
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1 ...")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True,
              help="auto: bf16 autocast on CPUs with AMX and on CUDA, else fp32.")
@click.option("--threads", type=click.IntRange(1, MAX_THREADS), help="Torch CPU threads per process.")
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt.")
@click.option("--single-future", is_flag=True,
              help="Train on the first ground truth of each sample only (the paper's MSE and Variety rows).")
@click.option("--mirror/--no-mirror", default=True, show_default=True,
              help="Augment: mirror half the training samples left-right at random.")
@click.option("--mirror-anchors/--no-mirror-anchors", default=True, show_default=True,
              help="Fit the K anchors on the training futures and their left-right mirror images (the "
              "distribution --mirror trains on: left and right turns alike), or on the futures as stored.")
@click.option("--anchor-source", type=click.Choice(ANCHOR_SOURCES), default="all", show_default=True,
              help="Fit the prior (mlp, linear) or the K anchors on all training samples, or on the real ones only "
              "(the test domain's futures; all of them where the training set has no real samples).")
@click.option("--prior-futures", type=click.Choice(PRIOR_FUTURES), default="first", show_default=True,
              help="--prior mlp: fit the prior's K futures on each sample's first future, or on every future "
              "(a synthetic sample's forks as further rows of its past: K modes the map network starts from; "
              "real samples have one future, so real-only runs do not change).")
@click.option("--leftover", type=click.Choice(LEFTOVER), default="none", show_default=True,
              help="Multimodality loss: predictions left unmatched go to their nearest future (the paper) or "
              "are not trained (none: with one ground truth, only the best prediction learns).")
@click.option("--weighting", type=click.Choice(WEIGHTS), default="sample", show_default=True,
              help="Loss terms averaged per sample first (every sample weighs the same whatever its number of "
              "futures; the default since recipe 5, adopted on validation drives), or over all trained "
              "(prediction, future) pairs of the batch (pair: the paper's; a synthetic sample with three "
              "futures then weighs three KITTI windows).")
@click.option("--syn-speed-balance", default=0.0, show_default=True, type=Finite(0, 1),
              help="--mix balanced: draw the synthetic half of each batch with weight share^-B, share the part of "
              "the synthetic set in the sample's past-speed bin (<1, 1-5, 5-10, 10-15, >=15 m/s): 0 as generated, "
              "1 every speed bin equally often (more of the fast motion real windows have few of).")
@click.option("--grad-clip", default=1.0, show_default=True, type=Finite(0, 1e6),
              help="Clip the gradient's norm to this before every step (0: no clipping). At 1.0 it binds on "
              "every step of a cpu-budget run (norms 8-90), so each batch moves the weights by the same amount "
              "whatever its loss.")
@click.option("--cost", type=click.Choice(COSTS), default="squared", show_default=True,
              help="A (prediction, future) pair's cost in every loss: the mean over the 40 steps of the squared "
              "distance (m², the paper's), or of the distance itself (m, the unit of ADE/FDE: far-off windows "
              "weigh in proportion, not squared).")
@click.option("--map-dropout", default=0.0, show_default=True, type=Finite(0, 1),
              help="Blank the map crops (all background) of this share of the training samples, drawn per "
              "sample from the seed: a regulariser against learning the training maps by heart (1: a "
              "past-only network, what the map is worth).")
@click.option("--checkpoint-every", type=click.IntRange(min=1), help="Also write last.pt every N steps "
              "(mid-epoch; --resume continues from there).")
@click.option("--prior", type=click.Choice(PRIORS), default="mlp", show_default=True,
              help="What the decoded offsets are residuals over: the K futures of a past-only MLP (mlp, no anchors; "
              "recipe 6), the last step plus K anchors (velocity, recipe 5 and before; --no-velocity-prior: "
              "standing still) or a least-squares affine map of the past plus K anchors (linear); mlp and linear "
              "are fitted on the training samples and their mirror images when training starts and kept in the "
              "checkpoint. --velocity-points applies to velocity only, --no-anchors and --mirror-anchors to "
              "velocity and linear.")
@click.option("--no-anchors", is_flag=True, help="Start the K futures from one baseline, not from K k-means "
              "anchors of the training futures.")
@click.option("--dump-rank-weights", is_flag=True, hidden=True)
def main(shards, val_shards, eval_shards, out, epochs, loss, mix, real_share, real_share_end, init, order, synthetic,
         synthetic_per_epoch, batch_size, lr, schedule, seed, max_steps, limit, eval_limit, width, dropout, no_attention, no_velocity_prior, velocity_points,
         workers, device,
         precision, threads, resume, single_future, mirror, mirror_anchors, anchor_source, prior_futures, leftover, weighting, syn_speed_balance, grad_clip, cost, map_dropout, checkpoint_every,
         no_anchors, prior, dump_rank_weights) -> None:
    """Train the paper's multi-future predictor on shard directories."""
    cfg = TrainConfig(shards=[str(s) for s in shards], val_shards=[str(s) for s in val_shards],
                      eval_shards=[str(s) for s in eval_shards], out=str(out),
                      epochs=epochs, loss=loss, mix=mix, real_share=real_share,
                      real_share_end=real_share_end,
                      init=str(init) if init else None, order=order, synthetic=synthetic,
                      synthetic_per_epoch=synthetic_per_epoch, batch_size=batch_size, lr=lr, schedule=schedule, seed=seed,
                      max_steps=max_steps, limit=limit, eval_limit=eval_limit, workers=workers, device=device,
                      precision=precision, threads=threads, resume=resume, single_future=single_future,
                      mirror=mirror, mirror_anchors=mirror_anchors, anchor_source=anchor_source, prior_futures=prior_futures, leftover=leftover, weighting=weighting, syn_speed_balance=syn_speed_balance, grad_clip=grad_clip, cost=cost,
                      map_dropout=map_dropout, checkpoint_every=checkpoint_every,
                      dump_rank_weights=dump_rank_weights)
    model_cfg = ModelConfig(width=width, dropout=dropout, attention=not no_attention, velocity_prior=not no_velocity_prior,
                            velocity_points=velocity_points, anchors=not no_anchors and prior != "mlp", prior=prior)
    train(cfg, model_cfg, log=lambda s: print(s, flush=True))


if __name__ == "__main__":
    main(prog_name="python -m predictor.train")
