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
import functools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import click
import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, Sampler

from predictor.checkpoint import load_checkpoint, save_checkpoint
from predictor.cli import Command, Progress, note, pick_device, set_threads, use_bf16
from predictor.data import BalancedBatchSampler, ShardDataset, collate, mirror, trajectories
from predictor.errors import PredictorError
from predictor.evaluate import evaluate_model, write_text_atomic
from predictor.guards import cap_to_cpus, check_shard_sets, refuse_inside
from predictor.losses import LEFTOVER, WEIGHTS, Loss, loss_fn
from predictor.model import ModelConfig, Predictor, fit_anchors, fit_linear_prior, fit_mlp_prior
from synthtraj.limits import MAX_THREADS, MAX_WORKERS, SEED32_MAX
from synthtraj.options import InputPath, OutputDir
from synthtraj.settings import check, config_options, options, resolve, setting, table, to_toml
from synthtraj.store.files import atomic_write
from synthtraj.store.outdir import OutputLock

MAX_EPOCHS = 100_000  # documented maxima of the training settings
MAX_STEPS = 10**9
MAX_BATCH = 65536
MAX_SAMPLES = 10**8
MAX_LR = 10.0


@dataclass
class TrainConfig:
    """Training settings, each with its default, range and help (synthtraj.settings). Optimiser settings are
    ours: the paper does not give them."""

    shards: list[str] = setting(
        help="Training shard directory (repeatable: real and synthetic).", factory=list)
    val_shards: list[str] = setting(
        help="Validation shards (e.g. synthtraj convert --split val), evaluated every epoch; best.pt is the "
        "epoch with their lowest FDE@4s (repeatable).", factory=list)
    eval_shards: list[str] = setting(
        help="Test shards, evaluated every epoch and reported in metrics.jsonl only, never used to pick a "
        "model (repeatable).", factory=list)
    out: str | None = setting(None, "Run folder (default: runs/<date>-<time>/).", type=str)
    epochs: int = setting(10, "Passes over the training set (or its larger half with --mix balanced).",
                          range=f"[1, {MAX_EPOCHS}]")
    max_steps: int | None = setting(None, "Stop after this many optimiser steps in all.", type=int,
                                    range=f"[1, {MAX_STEPS}]")
    loss: str = setting(
        Loss.multimodality.value, "The paper's three losses: multimodality (every future matched to a "
        "prediction), variety (best of K) or mse.", choices=tuple(m.value for m in Loss))
    mix: str = setting(
        "none", "balanced: every batch a fixed share real (any converted set), the rest synthetic.",
        choices=("none", "balanced"))
    real_share: float = setting(0.5, "mix balanced: the share of real samples in every batch (paper: half).",
                                range="(0, 1)")
    init: str | None = setting(
        None, "Start from this checkpoint's weights (fine-tuning): a new optimiser and schedule; --resume "
        "goes on from OUT instead.", type=str)
    synthetic: str = setting(
        "none", "on-the-fly: fresh synthetic samples every epoch, generated in the loader workers "
        "(predictor.stream).", choices=("none", "on-the-fly"))
    synthetic_per_epoch: int = setting(
        16000, "synthetic on-the-fly: generated samples per epoch, all processes.",
        range=f"[1, {MAX_SAMPLES}]")
    batch_size: int = setting(64, "Samples per batch and process.", range=f"[1, {MAX_BATCH}]")
    lr: float = setting(1e-3, "Peak learning rate of Adam.", range=f"(0, {MAX_LR:g}]")
    schedule: str = setting("cosine", "Learning rate: cosine decay to 0 over the run, or constant.",
                            choices=("cosine", "constant"))
    grad_clip: float = setting(1.0, "Clip the gradient's norm to this before every step (0: no clipping).",
                               range="[0, 1e6]")
    seed: int = setting(0, "Seed of the weights, batches, flips and dropout.", range=f"[0, {SEED32_MAX}]")
    limit: int | None = setting(None, "First N samples of each training directory.", type=int,
                                range=f"[1, {MAX_SAMPLES}]")
    eval_limit: int | None = setting(None, "First N samples of each val and eval directory.", type=int,
                                     range=f"[1, {MAX_SAMPLES}]")
    workers: int = setting(
        1, "DataLoader worker processes per training process (0: load in the training process).",
        range=f"[0, {MAX_WORKERS}]")
    device: str = setting("auto", "auto (cuda where available), cpu, cuda, cuda:1 ...")
    precision: str = setting("auto", "auto: bf16 autocast on CPUs with AMX and on CUDA, else fp32.",
                             choices=("auto", "bf16", "fp32"))
    threads: int | None = setting(
        None, "Torch CPU threads per process (default: the CPUs this process may run on, shared among the "
        "processes of this machine).", type=int, range=f"[1, {MAX_THREADS}]")
    resume: bool = setting(False, "Continue the run in OUT from its last.pt.")
    single_future: bool = setting(
        False, "Train on the first ground truth only (the paper's MSE and Variety rows).")
    mirror: bool = setting(True, "Mirror half the training samples left-right at random (ours).")
    leftover: str = setting(
        "none", "multimodality: predictions left unmatched go to their nearest future (nearest, the paper's) "
        "or are not trained (none, ours).", choices=LEFTOVER)
    weighting: str = setting(
        "sample", "Loss terms averaged per sample first (ours), or over all (prediction, future) pairs of "
        "the batch (pair, the paper's).", choices=WEIGHTS)
    checkpoint_every: int | None = setting(
        None, "Also write last.pt every N optimiser steps (mid-epoch, resumable).", type=int,
        range=f"[1, {MAX_STEPS}]")
    dump_rank_weights: bool = setting(
        False, "Write rank{r}.pt at the end (the distributed test compares them).")

    def validate(self) -> None:
        """PredictorError naming the setting (its flag where train has one) for a bad value or combination."""
        check(self, PredictorError, TRAIN_FLAGS)
        if not self.shards and self.synthetic == "none":
            raise PredictorError("--shards: give at least one training shard directory (or synthetic = "
                                 "\"on-the-fly\" in --config)")
        if self.out is not None and Path(self.out).exists() and not Path(self.out).is_dir():
            raise PredictorError(f"-o/--out {self.out}: exists and is not a folder")


# the settings `python -m predictor.train` has a flag for (with ModelConfig's `width`); the rest: --config
TRAIN_FLAGS = ("shards", "val_shards", "eval_shards", "out", "epochs", "max_steps", "loss", "mix", "init",
               "batch_size", "lr", "seed", "workers", "device", "threads", "resume")


def _write_metrics(path: Path, record: dict) -> None:
    """Rewrite metrics.jsonl atomically with `record` as its last line; lines of this and later epochs (left
    by a run that stopped before their checkpoint) are dropped, so every line has its checkpoint."""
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


def _anchor_trajectories(cfg: TrainConfig, model_cfg: ModelConfig,
                         n: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Past (N, 20, 2) and first future (N, 40, 2) of up to n training samples, metres, to fit the prior and
    anchors on: evenly spread over the training shards, or the stream's first samples when training on-the-fly
    only."""
    if cfg.shards:
        ds = ShardDataset(cfg.shards, model_cfg, limit=cfg.limit)
        return trajectories(ds, np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).astype(int)))
    from predictor.stream import GeneratedSamples

    ds = GeneratedSamples(min(n, 2000), model_cfg, seed=cfg.seed)
    ds.prefetch(list(range(len(ds))))
    return trajectories(ds)


def default_run_folder(world: int = 1) -> Path:
    """runs/<date>-<time>/ (runs/<date>-<time>-2/ ... where taken); a distributed run must name its own."""
    if world > 1:
        raise PredictorError("-o/--out: name the run folder of a distributed run (every process writes "
                             "there)")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path, k = Path("runs") / stamp, 2
    while path.exists():
        path, k = Path("runs") / f"{stamp}-{k}", k + 1
    return path


def train(cfg: TrainConfig, model_cfg: ModelConfig, log=print) -> dict:
    """Run training; returns the last epoch's record. Rank 0 writes the output folder (cfg.out, or a new
    runs/<date>-<time>/) and, last, a line naming the checkpoint written."""
    cfg.validate()
    model_cfg.validate()
    rank, world, local_world = _distributed()
    set_threads(cfg.threads, local_world)
    device = pick_device(cfg.device)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.out is None:
        cfg = replace(cfg, out=str(default_run_folder(world)))
    _check_paths(cfg)
    cfg.workers = cap_to_cpus(cfg.workers, "--workers")
    created = not Path(cfg.out).exists()
    try:
        with OutputLock(cfg.out, "-o/--out") if rank == 0 else contextlib.nullcontext():
            return _train(cfg, model_cfg, rank, world, device, log)
    except Exception:
        out = Path(cfg.out)
        if rank == 0 and created and out.is_dir() and {p.name for p in out.iterdir()} <= {"config.toml"}:
            (out / "config.toml").unlink(missing_ok=True)
            out.rmdir()  # a run that failed before its first checkpoint leaves no folder
        raise
    finally:
        if world > 1:
            dist.destroy_process_group()


def _check_paths(cfg: TrainConfig) -> None:
    """PredictorError when the output folder is (inside) a shard set it reads, or --init is a file it
    writes."""
    refuse_inside(cfg.out, "-o/--out", {"--shards": cfg.shards, "--val-shards": cfg.val_shards,
                                        "--eval-shards": cfg.eval_shards})
    ours = ("last.pt", "best.pt")
    if cfg.init and Path(cfg.init).resolve() in {(Path(cfg.out) / n).resolve() for n in ours}:
        raise PredictorError(f"--init {cfg.init}: a file this run writes (-o {cfg.out}); "
                             "copy it elsewhere first")


def _diverged(step: int, what: str, pred: torch.Tensor, index: torch.Tensor, ds) -> PredictorError:
    """The error that stops a run whose loss or gradient is not finite: the step and the batch's samples
    (those with non-finite predictions where there are any; at most 5 named)."""
    bad = ~torch.isfinite(pred.detach().float()).flatten(1).all(1).cpu()
    picked = index[bad] if bad.any() else index
    names = [ds.name(int(i)) if hasattr(ds, "name") else f"item {int(i)}" for i in picked[:5]]
    more = f" and {len(picked) - 5} more" if len(picked) > 5 else ""
    return PredictorError(f"step {step}: the {what} is not finite (NaN or inf); "
                          f"batch samples {', '.join(names)}{more}; stopped, the last checkpoint is kept")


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


def build_loader(cfg: TrainConfig, model_cfg: ModelConfig, train_ds: ShardDataset | None, rank: int,
                 world: int):
    """The training (sampler, loader) for cfg: balanced or shuffled batches over the shard directories, or
    the on-the-fly stream. sampler has `set_epoch` and `skip` (batches of the epoch not loaded);
    len(loader) is the batches of a whole epoch."""
    if cfg.synthetic == "on-the-fly":  # generated in the loader workers; --mix as over shard directories
        from predictor.stream import stream_loader

        return stream_loader(cfg, model_cfg, train_ds, rank, world)
    if cfg.mix == "balanced":
        batches = BalancedBatchSampler(train_ds.real, cfg.batch_size, cfg.seed, rank, world, cfg.real_share)
    else:
        if len(train_ds) < cfg.batch_size * world:
            raise PredictorError(f"--shards: {len(train_ds)} samples, fewer than one batch of "
                                 f"{cfg.batch_size} per process ({world} processes); lower --batch-size")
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


@dataclass
class _State:
    """Where a run stands: the epoch to run next, batches of it already done (a mid-epoch resume) and their
    partial sums, optimiser steps, the best validation metric, the RNG state to restore after the loader."""

    epoch: int = 0
    skip: int = 0
    step: int = 0
    best_metric: float = math.inf
    partial: dict = field(default_factory=dict)
    rng_after_iter: torch.Tensor | None = None


def _restore(cfg: TrainConfig, ckpt: dict, model: Predictor, opt, last: Path) -> _State:
    """Weights, optimiser and position of a run resumed from checkpoint `ckpt`."""
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    st = _State(step=ckpt.get("step", 0), best_metric=ckpt["best_metric"])
    if ckpt.get("batch") is not None:  # written mid-epoch: go on inside that epoch
        st.epoch, st.skip, st.partial = ckpt["epoch"], ckpt["batch"], ckpt.get("partial", {})
        st.rng_after_iter = ckpt.get("rng")  # the epoch's loader iterator had drawn its seed before it
    else:
        st.epoch = ckpt["epoch"] + 1
        if "rng" in ckpt:  # dropout (and loader seeds) continue as if never interrupted
            torch.set_rng_state(ckpt["rng"])
    if st.epoch >= cfg.epochs or (cfg.max_steps is not None and st.step >= cfg.max_steps):
        raise PredictorError(f"{last}: already trained {st.epoch} epochs ({st.step} steps); raise --epochs "
                             "or --max-steps to continue")
    return st


def _fit_prior(cfg: TrainConfig, model_cfg: ModelConfig, model: Predictor, talk: bool) -> None:
    """Fit the prior (mlp, linear) and the anchors of a fresh run on the training samples (before DDP, which
    broadcasts rank 0's buffers and weights)."""
    note(f"fitting the {model_cfg.prior} prior{' and anchors' if model_cfg.anchors else ''} on the training "
         "samples ...", talk)
    past, fut = _anchor_trajectories(cfg, model_cfg)
    linear = None
    if model_cfg.prior == "linear":
        linear = fit_linear_prior(past, fut, mirror=cfg.mirror)
        model.linear.copy_(torch.from_numpy(linear))
    elif model_cfg.prior == "mlp":
        fit_mlp_prior(model, past, fut, seed=cfg.seed, mirror=cfg.mirror)
    if model_cfg.anchors:
        try:
            anchors = fit_anchors(past, fut, model_cfg, seed=cfg.seed, mirror=True, linear=linear)
        except ValueError as e:
            raise PredictorError(f"--shards: {e} to fit the anchors on (more samples, or anchors = false in "
                                 "--config)") from None
        model.anchors.copy_(torch.from_numpy(anchors))


def _datasets(cfg: TrainConfig, model_cfg: ModelConfig, talk: bool):
    """Training, validation and test datasets (None where not given)."""
    train_ds = ShardDataset(cfg.shards, model_cfg, limit=cfg.limit) if cfg.shards else None
    val_ds = ShardDataset(cfg.val_shards, model_cfg, limit=cfg.eval_limit) if cfg.val_shards else None
    eval_ds = ShardDataset(cfg.eval_shards, model_cfg, limit=cfg.eval_limit) if cfg.eval_shards else None
    named = (("training", train_ds), ("validation", val_ds), ("test", eval_ds))
    sizes = [f"{len(d)} {name}" for name, d in named if d is not None]
    note(f"loading shards: {', '.join(sizes) or 'on-the-fly synthetic'} samples ...", talk)
    return train_ds, val_ds, eval_ds


def _start(cfg: TrainConfig, model_cfg: ModelConfig, device: torch.device, last: Path
           ) -> tuple[Predictor, torch.optim.Optimizer, _State, dict | None]:
    """(model, optimiser, run position, checkpoint resumed or None) of a run: seeded, restored from last.pt
    on --resume, or the weights of --init."""
    ckpt = _open_run(cfg, model_cfg, last)
    check_shard_sets({"--shards": cfg.shards, "--val-shards": cfg.val_shards,
                      "--eval-shards": cfg.eval_shards})
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = Predictor(model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    st = _State() if ckpt is None else _restore(cfg, ckpt, model, opt, last)
    if ckpt is None and cfg.init:  # fine-tuning: the weights (and anchors) of another run, a fresh optimiser
        model.load_state_dict(_load_same_model(cfg.init, model_cfg, f"--init {cfg.init}")["model"])
    return model, opt, st, ckpt


def _announce(cfg: TrainConfig, model_cfg: ModelConfig, model: Predictor, sets: tuple, world: int,
              device: torch.device, bf16: bool, resumed: _State | None, log) -> None:
    """Write config.toml into the run folder and log the run's first line: data, model, processes, device."""
    train_ds, val_ds, eval_ds = sets
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.toml", to_toml({"train": table(cfg), "model": table(model_cfg)}))
    n_params = sum(p.numel() for p in model.parameters())
    log(f"train {len(train_ds)} samples ({int(train_ds.real.sum())} real) from {', '.join(cfg.shards) or '-'}"
        f"{' + on-the-fly synthetic' if cfg.synthetic != 'none' else ''}; "
        f"val {len(val_ds) if val_ds else 0}; eval {len(eval_ds) if eval_ds else 0}; model "
        f"{n_params / 1e6:.2f}M params, width {model_cfg.width}; "
        f"{world} process(es) x batch {cfg.batch_size}; {device}, {'bf16 autocast' if bf16 else 'fp32'}, "
        f"{torch.get_num_threads()} threads"
        f"{f'; resumed at epoch {resumed.epoch + 1}, step {resumed.step}' if resumed is not None else ''}")


def _checkpoint_state(cfg: TrainConfig, model_cfg: ModelConfig, model: Predictor, opt, st: _State,
                      validated: bool, epoch: int, batch: int | None = None, **extra) -> dict:
    """What last.pt / best.pt hold after `batch` batches of `epoch` (None: the whole epoch)."""
    return {"model": model.state_dict(), "optimizer": opt.state_dict(), "config": model_cfg.to_dict(),
            "train_config": asdict(cfg), "epoch": epoch, "batch": batch, "step": st.step,
            "best_metric": st.best_metric, "metric": "val_fde_4s" if validated else None,
            "rng": torch.get_rng_state(), **extra}


def _close_epoch(record: dict, epoch: int, st: _State, model: Predictor, sets: tuple, device, bf16: bool,
                 state, out: Path, log) -> None:
    """Rank 0 after an epoch: validation and test metrics into `record`, last.pt (best.pt when validation
    improved), then the metrics.jsonl line, logged."""
    _, val_ds, eval_ds = sets
    metric = _evaluate(record, "val", model, val_ds, device, bf16)
    _evaluate(record, "eval", model, eval_ds, device, bf16)
    improved = metric < st.best_metric
    st.best_metric = min(st.best_metric, metric)
    record["best_metric"] = st.best_metric if math.isfinite(st.best_metric) else None
    save_checkpoint(state(epoch), out / "last.pt")  # the checkpoint first: metrics.jsonl never lists an epoch
    if improved:                                    # without it
        save_checkpoint(state(epoch), out / "best.pt")
    _write_metrics(out / "metrics.jsonl", record)
    shown = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in record.items()}
    log(json.dumps(shown, allow_nan=False))


def _train(cfg: TrainConfig, model_cfg: ModelConfig, rank: int, world: int, device: torch.device,
           log) -> dict:
    """The run on this process (rank of world): start or resume, the epochs, the checkpoints; the last
    epoch's record."""
    out, main_rank = Path(cfg.out), rank == 0
    last, best = out / "last.pt", out / "best.pt"
    model, opt, st, ckpt = _start(cfg, model_cfg, device, last)
    train_ds, val_ds, eval_ds = _datasets(cfg, model_cfg, main_rank)
    sampler, loader = build_loader(cfg, model_cfg, train_ds, rank, world)
    if cfg.synthetic == "on-the-fly":
        train_ds = sampler
    if ckpt is None and (model_cfg.anchors or model_cfg.prior != "velocity") and not cfg.init:
        _fit_prior(cfg, model_cfg, model, main_rank)
    net = DistributedDataParallel(model) if world > 1 else model
    bf16 = use_bf16(cfg.precision, device)
    sets = (train_ds, val_ds, eval_ds)
    if main_rank:
        _announce(cfg, model_cfg, model, sets, world, device, bf16, st if ckpt is not None else None, log)
    state = functools.partial(_checkpoint_state, cfg, model_cfg, model, opt, st, val_ds is not None)
    record: dict = {}
    total_steps = run_steps(cfg, len(loader))
    step_fn = _make_step(cfg, net, model, opt, loss_fn(cfg.loss, cfg.leftover, cfg.weighting), device,
                         bf16, total_steps, train_ds)
    run = {"sampler": sampler, "loader": loader, "step": step_fn, "world": world, "rank": rank,
           "state": state, "last": last, "model": model, "device": device}
    for epoch in range(st.epoch, cfg.epochs):
        record = _epoch(cfg, epoch, st, run)
        if main_rank:
            _close_epoch(record, epoch, st, model, sets, device, bf16, state, out, log)
        if world > 1:
            dist.barrier()
        if cfg.max_steps is not None and st.step >= cfg.max_steps:
            break
    if cfg.dump_rank_weights:
        save_checkpoint({k: v.cpu() for k, v in model.state_dict().items()}, out / f"rank{rank}.pt")
    if main_rank:
        log(f"wrote {last}" + (f" and {best} (lowest validation FDE@4s)" if best.exists() else ""))
    return record


def _make_step(cfg: TrainConfig, net, model: Predictor, opt, criterion, device: torch.device, bf16: bool,
               total_steps: float, train_ds):
    """One optimiser step on a batch (past, crops, futures, mask on `device`; `index` its items of train_ds)
    at run step `step`; its loss. A loss or gradient that is not finite stops the run (`_diverged`)."""
    def step_fn(past, crops, futures, mask, step: int, index: torch.Tensor) -> float:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = net(past, crops)
        loss = criterion(pred.float(), futures, mask)
        if not math.isfinite(loss_value := loss.item()):
            raise _diverged(step + 1, "loss", pred, index, train_ds)
        for g in opt.param_groups:  # from the step count alone, so a resumed run continues alike
            g["lr"] = cfg.lr * (0.5 + 0.5 * math.cos(math.pi * min(step / total_steps, 1.0))
                                if cfg.schedule == "cosine" else 1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0 and not torch.isfinite(torch.nn.utils.clip_grad_norm_(model.parameters(),
                                                                                   cfg.grad_clip)):
            raise _diverged(step + 1, "gradient", pred, index, train_ds)
        opt.step()
        return loss_value

    return step_fn


def _on_device(batch: dict, cfg: TrainConfig, device: torch.device,
               flips: torch.Generator) -> tuple[torch.Tensor, ...]:
    """A batch's past, crops, futures and mask on `device`, augmented as the config says: first future only,
    mirrored (the flips drawn from the epoch's generator)."""
    past, crops = batch["past"].to(device), batch["crops"].to(device)
    futures, mask = batch["futures"].to(device), batch["mask"].to(device)
    if cfg.single_future:
        mask = mask & (torch.arange(mask.shape[1], device=device) == 0)
    if cfg.mirror:
        flip = torch.rand(len(past), generator=flips) < 0.5
        past, crops, futures = mirror(past, crops, futures, flip.to(device))
    return past, crops, futures, mask


def _epoch(cfg: TrainConfig, epoch: int, st: _State, run: dict) -> dict:
    """The batches of one epoch (from `st.skip` on), with the progress bar and mid-epoch checkpoints; its
    record (epoch, step, train loss, samples, seconds). `run`: sampler, loader, step, world, rank, state (the
    checkpoint dict maker), last (its path), model, device."""
    sampler, loader, world, rank = run["sampler"], run["loader"], run["world"], run["rank"]
    main_rank = rank == 0
    flips = torch.Generator().manual_seed((cfg.seed * 100_003 + epoch) * 1024 + rank)  # resumes alike
    for _ in range(st.skip if cfg.mirror else 0):  # the flips of the batches done before the resume
        torch.rand(cfg.batch_size, generator=flips)
    sampler.set_epoch(epoch)
    sampler.skip = st.skip
    run["model"].train()
    t0 = time.perf_counter() - st.partial.get("seconds", 0.0)
    p = st.partial
    seen, loss_sum, n_batches = p.get("seen", 0), p.get("loss_sum", 0.0), p.get("batches", 0)
    left = len(loader) if cfg.max_steps is None else min(len(loader), st.skip + cfg.max_steps - st.step)
    bar = Progress(left, f"epoch {epoch + 1}/{cfg.epochs}", main_rank)
    batches = iter(loader)
    if st.rng_after_iter is not None:
        torch.set_rng_state(st.rng_after_iter)
        st.rng_after_iter = None
    for j, batch in enumerate(batches, start=st.skip):
        past, crops, futures, mask = _on_device(batch, cfg, run["device"], flips)
        loss = run["step"](past, crops, futures, mask, st.step, batch["index"])
        st.step += 1
        seen += len(past)
        loss_sum += loss
        n_batches += 1
        rate = seen * world / (time.perf_counter() - t0)
        bar.update(j + 1, f"loss {loss_sum / n_batches:.3f} {rate:.0f} samples/s")
        if cfg.max_steps is not None and st.step >= cfg.max_steps:
            break
        if main_rank and cfg.checkpoint_every and st.step % cfg.checkpoint_every == 0 and j + 1 < len(loader):
            partial = {"seen": seen, "loss_sum": loss_sum, "batches": n_batches,
                       "seconds": time.perf_counter() - t0}
            save_checkpoint(run["state"](epoch, j + 1, partial=partial), run["last"])
    bar.close()
    st.skip, st.partial = 0, {}
    train_time = time.perf_counter() - t0
    return {"epoch": epoch, "step": st.step, "train_loss": loss_sum / max(n_batches, 1), "loss": cfg.loss,
            "train_samples": seen * world, "train_seconds": round(train_time, 2),
            "samples_per_s": round(seen * world / train_time, 1)}


# The seed paper's recipe as its text gives it: its head (no anchors, leftovers to the nearest future, plain
# offsets), the loss over all pairs, no mirroring, a constant learning rate (it gives no schedule)
PAPER = {"train": {"leftover": "nearest", "weighting": "pair", "mirror": False, "schedule": "constant"},
         "model": {"prior": "velocity", "velocity_prior": False, "anchors": False}}
PRESETS = {"paper": PAPER}


def resolve_configs(ctx) -> tuple[TrainConfig, ModelConfig]:
    """TrainConfig and ModelConfig from the defaults, --preset, --config and the flags."""
    objs = resolve(ctx, {"train": TrainConfig(), "model": ModelConfig()},
                   {"train": TRAIN_FLAGS, "model": ("width",)}, PRESETS, PredictorError)
    return objs["train"], objs["model"]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@options(TrainConfig, TRAIN_FLAGS[:8], short={"out": "-o"}, types={
    "shards": InputPath(), "val_shards": InputPath(), "eval_shards": InputPath(), "out": OutputDir()})
@options(TrainConfig, TRAIN_FLAGS[8:10], types={"init": InputPath()})
@options(ModelConfig, ("width",))
@options(TrainConfig, TRAIN_FLAGS[10:])
@config_options(tuple(PRESETS))
@click.pass_context
def main(ctx: click.Context, **_) -> None:
    """Train the paper's multi-future predictor on shard directories.

    Every setting has a default (shown below; the rest in --print-config); --preset paper starts from the
    seed paper's recipe, --config FILE.toml from a file. The run folder gets config.toml, metrics.jsonl,
    last.pt and, with --val-shards, best.pt.
    """
    cfg, model_cfg = resolve_configs(ctx)
    if ctx.params["print_config"]:
        click.echo(to_toml({"train": table(cfg), "model": table(model_cfg)}), nl=False)
        return
    train(cfg, model_cfg, log=lambda s: print(s, flush=True))


if __name__ == "__main__":
    main(prog_name="python -m predictor.train")
