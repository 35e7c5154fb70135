"""The paper's experiments on KITTI, one command per family; each generates its data, trains, evaluates.

python -m predictor.experiments main      --budget cpu -o results/   # Table 2: real / synthetic / mixed,
                                                                     # the paper recipe + CV, linear, Kalman,
                                                                     # MLP baselines
python -m predictor.experiments losses    --budget cpu -o results/   # Table 3: MSE / Variety /
                                                                     # Multimodality, mixed
python -m predictor.experiments ablations --budget cpu -o results/   # Table 4: no noise / shift /
                                                                     # unreachable, N=1, no attention
python -m predictor.experiments clusters  --budget cpu -o results/   # Fig. 4: C = 20, 40, 60, 80
python -m predictor.experiments mixing    --budget cpu -o results/   # fair mixing: pair weight (the paper's),
                                                                     # clean train, 2x steps, 3/4 real per
                                                                     # batch, synthetic pre-training
python -m predictor.experiments futures|maps|motion ...              # generator variants, mixed
python -m predictor.experiments map       --budget cpu -o results/   # real / mixed with and without the map
                                                                     # (past only)
python -m predictor.experiments report -o results/                   # results/README.md (+ README headline)
                                                                     # from the JSON

`--seed 0 --seed 1 --seed 2` runs a family for each seed in turn (its own synthetic set and training run);
the report gives every row's mean and min–max over the seeds found in results/, the paper's number beside it.

Every run of a family trains for the same number of optimiser steps (the budget; rows marked 2x get twice as
many), on the KITTI train split converted once, synthetic data generated once per generator setting, and is
evaluated once at its end on the 2907 KITTI test windows (`mantra` protocol): the model of the last step,
never one picked on the test set. Everything lands under --work (data, run folders with a checkpoint every
epoch and every `checkpoint_every` steps); a family that is run again skips finished runs and resumes an
interrupted one from its last checkpoint, mid-epoch included. Raw numbers go to
results/<family>-<budget>[-seedN].json with protocol, budget, seed, hardware, load average, wall time and git
commit.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import click
import torch

import synthtraj
from predictor.baselines import NAMES, fit_baseline
from predictor.checkpoint import load_checkpoint
from predictor.cli import Command, set_threads
from predictor.data import ShardDataset, trajectories
from predictor.errors import PredictorError
from predictor.evaluate import evaluate_model, write_text_atomic
from predictor.metrics import evaluate_arrays
from predictor.model import ModelConfig
from predictor.train import MAX_SAMPLES, MAX_STEPS, TrainConfig, train
from predictor.train import PAPER as PAPER_TRAINING
from synthtraj.generator.chain import ChainConfig
from synthtraj.generator.samples import CONTINUATIONS
from synthtraj.options import CLUSTERS, MAX_THREADS, SEED32_MAX, InputPath, OutputDir, OutputFile, seed_type
from synthtraj.settings import default_of


# The paper's numbers (KITTI, K = 5, metres), per family: the table they come from, its rows (ADE and FDE at
# 1-4 s where given) and which of our rows each stands beside.
def _m(*v: float) -> dict[str, float]:
    keys = [f"ade_{i}s" for i in range(1, 5)] + [f"fde_{i}s" for i in range(1, 5)]
    return dict(zip(keys, v)) if len(v) == 8 else {"ade_4s": v[0], "fde_4s": v[1]}


PAPER_MIXED = _m(0.22, 0.38, 0.59, 0.89, 0.35, 0.73, 1.29, 2.27)
PAPER_REAL = _m(0.31, 0.53, 0.78, 1.24, 0.51, 0.95, 1.63, 2.95)
PAPER = {
    "main": {"table": "Table 2", "rows": {
        "Kalman": _m(0.51, 1.14, 1.99, 3.03, 0.97, 2.54, 4.71, 7.41),
        "Linear": _m(0.20, 0.49, 0.96, 1.64, 0.40, 1.18, 2.56, 4.73),
        "MLP": _m(0.20, 0.49, 0.93, 1.53, 0.40, 1.17, 2.39, 4.12),
        "MANTRA": _m(0.17, 0.36, 0.61, 0.94, 0.30, 0.75, 1.43, 2.48),
        "ours synthetic": _m(0.32, 0.54, 0.85, 1.31, 0.52, 1.01, 1.90, 3.44),
        "ours real": PAPER_REAL,
        "ours mixed": PAPER_MIXED},
        "match": {"Kalman": "Kalman", "linear": "Linear", "MLP (K=1)": "MLP", "synthetic": "ours synthetic",
                  "real": "ours real", "mixed": "ours mixed",
                  "synthetic, then real (fine-tuned)": "ours mixed", "paper recipe (real)": "ours real",
                  "paper recipe (mixed)": "ours mixed"}},
    "losses": {"table": "Table 3", "rows": {
        "MSE": _m(0.35, 0.68, 1.16, 1.81, 0.59, 1.42, 2.75, 4.68),
        "Variety Loss": _m(0.34, 0.54, 0.80, 1.19, 0.53, 0.94, 1.70, 3.03),
        "Multimodality Loss": PAPER_MIXED},
        "match": {"mse": "MSE", "variety": "Variety Loss", "multimodality": "Multimodality Loss"}},
    "ablations": {"table": "Table 4", "rows": {
        "Ours": PAPER_MIXED,
        "No LiDAR noise": _m(0.23, 0.40, 0.62, 0.92, 0.37, 0.75, 1.34, 2.35),
        "No trajectory shift": _m(0.26, 0.45, 0.68, 0.99, 0.43, 0.83, 1.42, 2.40),
        "No unreachable roads": _m(0.29, 0.48, 0.72, 1.06, 0.47, 0.87, 1.50, 2.62),
        "Single chain states": _m(0.37, 0.55, 0.81, 1.18, 0.54, 0.97, 1.68, 2.91),
        "No attention": _m(0.42, 0.80, 1.31, 2.02, 0.70, 1.61, 3.03, 5.15)},
        "match": {"full model": "Ours", "no lidar noise": "No LiDAR noise", "no shift": "No trajectory shift",
                  "no unreachable roads": "No unreachable roads",
                  "single chain states (N=1)": "Single chain states", "no attention": "No attention"}},
    # Fig. 4 is a plot: its text gives only C = 40 (the model of Table 2) as the best and "FDE under 3 m for
    # every C"; the other points are not in the text.
    "clusters": {"table": "Fig. 4", "rows": {"C=40 (Tables 2-4)": PAPER_MIXED},
                 "match": {"C=40": "C=40 (Tables 2-4)"},
                 "note": "Fig. 4 gives C = 20, 60, 80 only as a plot (FDE@4s under 3 m for every C, "
                         "best at 40)."},
    "mixing": {"table": "Table 2", "rows": {"ours real": PAPER_REAL, "ours mixed": PAPER_MIXED},
               "match": {"real": "ours real", "mixed": "ours mixed"},
               "note": "The paper does not measure these; its mixed (2.27) and real (2.95) rows for "
                       "reference."},
}


RECIPE = 6  # the training recipe's version (model head, loss rule, augmentation, schedule): in run folder
# names, so runs of an older recipe are never mistaken for finished runs of this one. 2: anchors, leftover
# none, mirror, cosine schedule. 3: the mirror is exact (column c -> 360 - c; 2 put the map 0.5 m off the
# track). 4: the anchors are fitted on the futures and their mirror images (predictor.train --mirror-anchors).
# 5: the loss is averaged per sample first (--weighting sample; 4 and before: over all pairs, the paper's).
# 6: the K futures are residuals over a past-only MLP's, fitted when training starts (--prior mlp, no anchors;
#    5 and before: over the last step's constant velocity plus K anchors, --prior velocity).


@dataclass(frozen=True)
class Budget:
    """How much training each run of a family gets. `full` is the paper-size setting for a GPU."""

    name: str
    width: int  # model width (paper: 256)
    steps: int  # optimiser steps per run, the same for every row of a family
    batch_size: int
    synthetic: int  # synthetic samples generated per generator setting (paper: ~16k)
    lr: float = default_of(TrainConfig, "lr")
    workers: int = default_of(TrainConfig, "workers")  # DataLoader worker processes
    precision: str = default_of(TrainConfig, "precision")
    # torch CPU threads (1: far faster on a busy CPU)
    threads: int | None = default_of(TrainConfig, "threads")
    # last.pt every N steps as well as every epoch (an interrupted run loses little)
    checkpoint_every: int = 250


BUDGETS = {
    "cpu": Budget("cpu", width=128, steps=1500, batch_size=32, synthetic=16000, workers=0),
    "long": Budget("long", width=128, steps=6000, batch_size=32, synthetic=16000, workers=0),
    "full": Budget("full", width=256, steps=20000, batch_size=64, synthetic=16000, checkpoint_every=1000),
}


@dataclass(frozen=True)
class Run:
    """One row of a table: which data (synthetic generator overrides, chain), which loss, which model."""

    name: str
    real: bool = True  # train on the KITTI train split
    synthetic: bool = False  # train on synthetic shards
    loss: str = default_of(TrainConfig, "loss")
    single_future: bool = default_of(TrainConfig, "single_future")  # the paper's MSE/Variety rows
    generator: tuple[tuple[str, object], ...] = ()  # GeneratorConfig overrides
    chain_order: int = default_of(ChainConfig, "order")
    chain_clusters: int = default_of(ChainConfig, "clusters")  # the embedded chain's
    attention: bool = default_of(ModelConfig, "attention")
    # K k-means anchors where the prior takes them (velocity, linear; False: paper's head)
    anchors: bool = True
    leftover: str = default_of(TrainConfig, "leftover")
    velocity_prior: bool = default_of(ModelConfig, "velocity_prior")
    prior: str = default_of(ModelConfig, "prior")
    mirror: bool = default_of(TrainConfig, "mirror")
    schedule: str = default_of(TrainConfig, "schedule")
    weighting: str = default_of(TrainConfig, "weighting")
    train_protocol: str = "mantra"  # KITTI train split protocol; "clean" keeps MANTRA's zeroed windows real
    steps_scale: int = 1  # times the budget's steps (2 with mixed data: as many real samples as real-only)
    real_share: float = default_of(TrainConfig, "real_share")  # mixed: the real share of every batch
    pretrain: bool = False  # start from the synthetic-only run of the same settings (then train on real)
    lr: float | None = None  # peak learning rate; None: the budget's

    def key(self) -> str:
        """Folder name of the run: its settings, not its name, so equal rows of two families share one run
        (main's mixed is losses' multimodality and ablations' full model). Settings at their defaults add
        nothing, so the folders of runs made before a setting existed stay valid."""
        parts = [self.data_key() if self.synthetic else "nosyn", "real" if self.real else "noreal", self.loss]
        parts += ["single"] * self.single_future + ["noattn"] * (not self.attention)
        parts += ["noanchors"] * (not self.anchors) + [f"left-{self.leftover}"] * (self.leftover != "none")
        parts += ["novel"] * (not self.velocity_prior) + ["nomirror"] * (not self.mirror)
        parts += [f"prior-{self.prior}"] * (self.prior != "mlp")
        parts += [f"lr-{self.schedule}"] * (self.schedule != "cosine")
        parts += ["wpair"] * (self.weighting != "sample")
        if self.real:
            parts += [f"train-{self.train_protocol}"] * (self.train_protocol != "mantra")
        parts += [f"rs{self.real_share:g}"] * (self.real_share != 0.5)
        parts += [f"from-{self.data_key()}"] * self.pretrain
        parts += [f"x{self.steps_scale}"] * (self.steps_scale != 1)
        parts += [f"lr{self.lr:g}"] if self.lr is not None else []
        return "_".join(parts).replace("=", "-")

    def pretraining(self) -> Run:
        """The synthetic-only run a `pretrain` row starts from (main's "synthetic" row for default
        settings)."""
        return replace(self, name=f"{self.name} (pre-training)", real=False, synthetic=True, pretrain=False,
                       steps_scale=1, real_share=0.5)

    def embedded_chain(self) -> bool:
        """Whether the run's chain settings are the embedded chain's (order 2, the default C)."""
        return (self.chain_order, self.chain_clusters) == (2, CLUSTERS)

    def data_key(self) -> str:
        """Name of the synthetic dataset this run needs (runs with equal keys share it). It carries
        synthtraj's version, so a new generator never reuses an older version's set or the runs trained on
        it."""
        parts = [f"{k}={'-'.join(f'{x:g}' for x in v) if isinstance(v, tuple) else v}"
                 for k, v in self.generator]
        if not self.embedded_chain():
            parts.append(f"chain-C{self.chain_clusters}-N{self.chain_order}")
        return "syn-" + ("-".join(parts) if parts else "default") + f"-v{synthtraj.__version__}"


MIXED = Run("mixed", real=True, synthetic=True)
REAL = Run("real", real=True)
# The synthetic-only run, then the real split from its last model (as many real steps as real-only)
FINE_TUNED = Run("synthetic, then real (fine-tuned)", real=True, pretrain=True)
# The paper's own recipe (predictor.train --preset paper): its head (no anchors, leftovers to the nearest
# future), no velocity prior, no mirror, a constant learning rate (the paper gives no schedule).
PAPER_RECIPE = {**PAPER_TRAINING["train"], **PAPER_TRAINING["model"]}
FAIR = {"weighting": "sample", "train_protocol": "clean"}
FAMILIES: dict[str, list[Run]] = {
    "main": [REAL, Run("synthetic", real=False, synthetic=True), MIXED, FINE_TUNED,
             replace(REAL, name="paper recipe (real)", **PAPER_RECIPE),
             replace(MIXED, name="paper recipe (mixed)", **PAPER_RECIPE)],
    "losses": [
        replace(MIXED, name="mse", loss="mse", single_future=True),
        replace(MIXED, name="variety", loss="variety", single_future=True),
        replace(MIXED, name="multimodality"),
    ],
    "ablations": [
        replace(MIXED, name="no lidar noise", generator=(("lidar_noise", False),)),
        replace(MIXED, name="no shift", generator=(("shift", False),)),
        replace(MIXED, name="no unreachable roads", generator=(("unreachable", False),)),
        replace(MIXED, name="single chain states (N=1)", chain_order=1),
        replace(MIXED, name="no attention", attention=False),
        replace(MIXED, name="no anchors", anchors=False),
        replace(MIXED, name="paper's head (no anchors, leftover nearest)", anchors=False, leftover="nearest"),
        replace(MIXED, name="full model"),
    ],
    "clusters": [replace(MIXED, name=f"C={c}", chain_clusters=c) for c in (20, 40, 60, 80)],
    # What kind of extra futures helps: none, every kept extra future on a fork where that leaves the path
    # (the default since 0.9.0), the chain's continuations only (0.5.0-0.8.0's default), half of them on
    # forks, every one on a fork with the near-path forks dropped (0.4.0's forks)
    "futures": [
        replace(MIXED, name="one future (--max-futures 1)", generator=(("max_futures", 1),)),
        replace(MIXED, name="forks where they leave the path (default since 0.9.0)"),
        replace(MIXED, name="continuations (0.8.0's default: --fork-share 0)",
                generator=tuple(CONTINUATIONS.items())),
        replace(MIXED, name="half forks (--fork-share 0.5)", generator=(("fork_share", 0.5),)),
    ],
    # Maps like the real ones the chain was fitted with (the default) against the paper's roads across the map
    "maps": [
        replace(MIXED, name="fitted maps (default)"),
        replace(MIXED, name="paper maps (--maps paper)", generator=(("maps", "paper"),)),
    ],
    # What each of 0.7.0's motion stages does, switched off alone (each switch changes only its own feature):
    # speeds matched to the real windows', pull-away futures of standing vehicles
    "motion": [
        replace(MIXED, name="default"),
        replace(MIXED, name="no speed matching (--no-match-speeds)", generator=(("match_speeds", False),)),
        replace(MIXED, name="no pull-away (--no-pull-away)", generator=(("pull_away", False),)),
    ],
    # Is mixing weighed fairly? Each switch alone, then all together; "real" and "mixed" are main's runs.
    "mixing": [
        REAL,
        MIXED,
        replace(MIXED, name="mixed, pair weight (the paper's; recipe 4 and before)", weighting="pair"),
        replace(MIXED, name="mixed, 3/4 real per batch", real_share=0.75),
        replace(FINE_TUNED, name="synthetic pre-training, real fine-tuning"),
        # the same pre-training, then as many real steps as the long budget (its real row: 6000 steps)
        replace(FINE_TUNED, name="synthetic pre-training, real fine-tuning at 4x steps", steps_scale=4),
        replace(REAL, name="real, clean train", train_protocol="clean"),
        replace(MIXED, name="mixed, clean train", train_protocol="clean"),
        replace(REAL, name="real, 2x steps", steps_scale=2),
        replace(MIXED, name="mixed, 2x steps (real exposure of real)", steps_scale=2),
        replace(REAL, name="real, fair (clean train, 2x steps)", train_protocol="clean", steps_scale=2),
        replace(MIXED, name="mixed, fair (per-sample, clean train, 2x steps)", steps_scale=2, **FAIR),
        # twice the peak learning rate (weighed on validation drives 9, 17, 51, 60: docs/experiments.md)
        replace(REAL, name="real, lr 2e-3", lr=2e-3),
        replace(MIXED, name="mixed, lr 2e-3", lr=2e-3),
    ],
}


def hardware() -> dict:
    """What the numbers were measured on. `cpu_id` (Linux: CPU family, model, AVX-512 or not) tells apart CPUs
    that share a model name: two "AMD EPYC" generations trained the same code and seed to FDEs 0.2-0.3 m
    apart."""
    cpu, info = platform.processor() or platform.machine(), {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    cpu = info.get("model name", cpu)
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    row = {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "torch": torch.__version__}
    if "cpu family" in info:
        avx = "avx512" if "avx512f" in info.get("flags", "").split() else "no avx512"
        row["cpu_id"] = f"family {info['cpu family']} model {info.get('model', '?')}, {avx}"
    return row


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


# ------------------------------------------------------------------------------------------------ data
def kitti_shards(kitti: Path, work: Path, split: str, protocol: str = "mantra") -> Path:
    """The KITTI split converted once under work/ (kitti-<split>, or kitti-<split>-clean)."""
    from synthtraj.generator.samples import convert_kitti
    from synthtraj.reports.inspection import check_dir

    out = work / (f"kitti-{split}" + (f"-{protocol}" if protocol != "mantra" else ""))
    if not (out / "manifest.json").exists() or check_dir(out):
        convert_kitti(kitti, out, split=split, protocol=protocol, overwrite=True)
    return out


def chain_for(run: Run, kitti: Path, work: Path):
    """The embedded chain for its own settings (C = 80, N = 2); others are fitted on the KITTI train split and
    cached (a cached file from before chain version 4, without window speeds, is refitted)."""
    from synthtraj.generator.chain import MarkovChain, default_chain
    from synthtraj.sources import kitti as kitti_mod

    if run.embedded_chain():
        return default_chain()
    path = work / f"chain-C{run.chain_clusters}-N{run.chain_order}.npz"
    if path.exists():
        chain = MarkovChain.load(path)
        if chain.window_speeds is not None:  # else fitted by a synthtraj before 0.7.0: refit
            return chain
    base = default_chain()  # the embedded chain's recipe (split, classes, seed) with this run's C and N
    prov = base.meta.get("provenance", {})
    split, classes = prov.get("split", "train"), prov.get("classes", "vehicles")
    tracks = [t.xy for t in kitti_mod.load_tracks(kitti, split, kitti_mod.resolve_classes(classes))]
    cfg = replace(base.config, clusters=run.chain_clusters, order=run.chain_order)
    MarkovChain.fit(tracks, cfg, kitti_mod.source_hashes(kitti), prov).save(path)
    return MarkovChain.load(path)


def synthetic_shards(run: Run, budget: Budget, kitti: Path, work: Path, seed: int) -> Path:
    """The run's synthetic dataset, generated once (resumed if interrupted)."""
    from synthtraj.generator.engines import generate_dataset
    from synthtraj.generator.samples import GeneratorConfig

    out = work / f"{run.data_key()}-n{budget.synthetic}-s{seed}"
    if not (out / "manifest.json").exists():
        cfg = replace(GeneratorConfig(), **dict(run.generator))
        generate_dataset(out, budget.synthetic, cfg, chain_for(run, kitti, work), seed=seed,
                         resume=out.exists())
    return out


# ------------------------------------------------------------------------------------------------ runs
def run_folder(run: Run, budget: Budget, work: Path, seed: int) -> Path:
    """Where a run's checkpoints and result.json live: keyed by budget, recipe, settings and seed."""
    budget_key = f"{budget.name}-w{budget.width}-s{budget.steps}-n{budget.synthetic}-r{RECIPE}"
    return work / "runs" / budget_key / (run.key() + (f"_seed{seed}" if seed else ""))


def run_one(run: Run, family: str, budget: Budget, kitti: Path, work: Path, seed: int,
            test: ShardDataset, log=click.echo) -> dict:
    """Train one row (resuming its folder, mid-epoch included) and evaluate its last model on the test
    split."""
    folder = run_folder(run, budget, work, seed)
    done = folder / "result.json"
    if done.exists():  # this run, or the same settings under another family's name, is finished
        return json.loads(done.read_text()) | {"name": run.name, "family": family}
    init, pre = None, None
    if run.pretrain:  # train (or find) the synthetic-only run first, then fine-tune its last model
        pre = run_one(run.pretraining(), family, budget, kitti, work, seed, test, log)
        init = str(run_folder(run.pretraining(), budget, work, seed) / "last.pt")
    shards = ([str(kitti_shards(kitti, work, "train", run.train_protocol))] if run.real else []) + (
        [str(synthetic_shards(run, budget, kitti, work, seed))] if run.synthetic else [])
    model_cfg = ModelConfig(width=budget.width, attention=run.attention,
                            anchors=run.anchors and run.prior != "mlp", velocity_prior=run.velocity_prior,
                            prior=run.prior)
    probe = ShardDataset(shards, model_cfg)
    steps = budget.steps * run.steps_scale
    steps_per_epoch = max(1, len(probe) // budget.batch_size)
    epochs = -(-steps // steps_per_epoch)
    last = folder / "last.pt"
    cfg = TrainConfig(shards=shards, out=str(folder), epochs=epochs, loss=run.loss,
                      mix="balanced" if run.real and run.synthetic else "none", real_share=run.real_share,
                      init=init, batch_size=budget.batch_size, lr=run.lr or budget.lr, schedule=run.schedule,
                      seed=seed, max_steps=steps, single_future=run.single_future, mirror=run.mirror,
                      leftover=run.leftover, weighting=run.weighting, workers=budget.workers,
                      precision=budget.precision, threads=budget.threads,
                      checkpoint_every=budget.checkpoint_every, resume=last.exists())
    log(f"[{family}] {run.name}: {len(probe)} training samples, {steps} steps of {budget.batch_size}")
    # else: killed after training
    if not (last.exists() and load_checkpoint(last)[1].get("step", 0) >= steps):
        train(cfg, model_cfg, log=log)
    train_s = _train_seconds(folder)
    model, ckpt = load_checkpoint(last)
    t1 = time.perf_counter()
    metrics = evaluate_model(model, test, batch_size=256)
    result = {"name": run.name, "family": family, "run": asdict(run), "metrics": metrics,
              "protocol": "mantra", "budget": asdict(budget), "seed": seed, "steps": ckpt["step"],
              "train_samples": len(probe), "train_seconds": round(train_s, 1),
              "eval_seconds": round(time.perf_counter() - t1, 1), "hardware": hardware(),
              "load_avg": [round(x, 2) for x in os.getloadavg()], "commit": git_commit()}
    if pre is not None:  # the run it started from
        result["pretrain"] = {"steps": pre["steps"], "train_seconds": pre["train_seconds"]}
    write_text_atomic(done, json.dumps(result, indent=2) + "\n")
    log(f"[{family}] {run.name}: FDE@4s {metrics['fde_4s']:.2f} m, ADE@4s {metrics['ade_4s']:.2f} m "
        f"({train_s / 60:.1f} min training)")
    return result


def _train_seconds(folder: Path) -> float:
    """Training seconds of a run, over its attempts: the epochs' train_seconds in metrics.jsonl (an epoch
    resumed mid-way counts its time before the interruption too; work redone after a kill counts once)."""
    lines = (folder / "metrics.jsonl").read_text().splitlines()
    return sum(json.loads(line)["train_seconds"] for line in lines if line.strip())


BASELINE_ROWS = ("cv", "linear", "kalman", "mlp", "mlp1")  # main's untrained or quickly fitted rows, in order


def baselines(kitti: Path, work: Path, test: ShardDataset, seed: int = 0, log=click.echo) -> list[dict]:
    """Constant velocity, least squares, the Kalman filter (noise fitted on train) and the MLP (trained on
    train, seeded) on the same test split, by the same metric code; each cached under work/baselines/."""
    rows, data = [], None
    for name in BASELINE_ROWS:
        seeded = name.startswith("mlp")
        path = work / "baselines" / (name + (f"-seed{seed}" if seeded else "") + ".json")
        if path.exists():
            rows.append(json.loads(path.read_text()))
            continue
        if data is None:
            data = trajectories(test), trajectories(ShardDataset([kitti_shards(kitti, work, "train")]))
        (past, future), train_xy = data
        t0 = time.perf_counter()
        model = fit_baseline(name, *train_xy, seed=seed)
        row = {"name": NAMES[name], "family": "main", "baseline": True,
               "metrics": evaluate_arrays(model.predict(past), future), "protocol": "mantra",
               "fit_seconds": round(time.perf_counter() - t0, 1), "hardware": hardware(),
               "commit": git_commit()}
        if seeded:
            row |= {"seed": seed, "seeded": True}
        if name == "kalman":
            row["fitted"] = model.fitted
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(row, indent=2) + "\n")
        log(f"[main] {row['name']}: FDE@4s {row['metrics']['fde_4s']:.2f} m ({row['fit_seconds']} s to fit)")
        rows.append(row)
    return rows


def run_family(family: str, budget: Budget, kitti: Path, work: Path, out: Path, seed: int,
               only: tuple[str, ...] = (), readme: Path | None = None) -> list[dict]:
    test = ShardDataset([kitti_shards(kitti, work, "test")], ModelConfig(width=budget.width))
    results = baselines(kitti, work, test, seed) if family == "main" else []
    for run in FAMILIES[family]:
        if only and run.name not in only:
            continue
        results.append(run_one(run, family, budget, kitti, work, seed, test))
        _write_results(out, family, budget, results, seed)
    _write_results(out, family, budget, results, seed)
    report(out, readme)
    return results


def _write_results(out: Path, family: str, budget: Budget, results: list[dict], seed: int = 0) -> None:
    """Write the family's rows; rows of earlier calls (e.g. with --only) that this one did not run stay."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{family}-{budget.name}{f'-seed{seed}' if seed else ''}.json"
    if path.exists():
        new = {r["name"] for r in results}
        kept = [r for r in load_results(path)["rows"] if r["name"] not in new]
        order = {name: i for i, name in enumerate(
            [NAMES[b] for b in BASELINE_ROWS] + [r.name for r in FAMILIES[family]])}
        results = sorted(kept + results, key=lambda r: order.get(r["name"], len(order)))
    write_text_atomic(path,
                      json.dumps({"family": family, "budget": budget.name, "seed": seed, "rows": results},
                                       indent=2) + "\n")


# ------------------------------------------------------------------------------------------------ report
def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _row_problem(r) -> str | None:
    """What is wrong with one results row (None: a row `family_table` and `seed_table` can print)."""
    if not isinstance(r, dict) or not isinstance(r.get("name"), str):
        return "a row without a name"
    m = r.get("metrics")
    if not isinstance(m, dict) or not all(_number(v) for v in m.values()) or not _number(m.get("n")):
        return f"row {r['name']!r}: metrics must be numbers, n included"
    if not isinstance(r.get("protocol"), str) or not isinstance(r.get("hardware", {}), dict):
        return f"row {r['name']!r}: protocol must be a string and hardware an object"
    if not isinstance(r.get("seed", 0), int):
        return f"row {r['name']!r}: seed must be an integer"
    if not r.get("baseline"):
        b = r.get("budget")
        if not (isinstance(b, dict) and isinstance(b.get("name"), str) and _number(b.get("width"))
                and _number(b.get("batch_size")) and _number(r.get("steps"))
                and _number(r.get("train_seconds"))):
            return f"row {r['name']!r}: needs budget (name, width, batch_size), steps and train_seconds"
        if not all(k in m for k in ("fde_4s", "ade_4s")):
            return f"row {r['name']!r}: metrics need fde_4s and ade_4s"
    return None


def load_results(path: Path) -> dict:
    """A family's results JSON ({family, budget, seed, rows}), checked; PredictorError naming the file."""
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise PredictorError(f"{path}: not a results JSON ({e})") from None
    if not (isinstance(data, dict) and isinstance(data.get("family"), str)
            and isinstance(data.get("budget"), str)
            and isinstance(data.get("seed", 0), int) and isinstance(data.get("rows"), list)):
        raise PredictorError(f"{path}: not a results JSON (needs family, budget, seed and a list of rows)")
    for r in data["rows"]:
        problem = _row_problem(r)
        if problem:
            raise PredictorError(f"{path}: {problem}")
    return data


COLS = [f"ade_{i}s" for i in range(1, 5)] + [f"fde_{i}s" for i in range(1, 5)]


def _row(name: str, m: dict, extra: str = "") -> str:
    vals = " | ".join(f"{m[c]:.2f}" if c in m else "–" for c in COLS)
    return f"| {name} | {vals} | {extra} |"


def _budget_text(r: dict) -> str:
    """A trained row's budget and wall time, its pre-training run's included."""
    pre = r.get("pretrain") or {"steps": 0, "train_seconds": 0}
    steps = f"{pre['steps']} synthetic + {r['steps']} real steps" if pre["steps"] else f"{r['steps']} steps"
    return (f"{r['budget']['name']}: width {r['budget']['width']}, {steps} × {r['budget']['batch_size']}, "
            f"{(r['train_seconds'] + pre['train_seconds']) / 60:.1f} min")


def family_table(data: dict) -> str:
    """One family's results (one seed) as a markdown table in the paper's layout, the paper's rows below
    ours."""
    head = "| method | " + " | ".join(f"{c[:3].upper()} {c[4:]}" for c in COLS) + " | budget, wall time |"
    lines = [head, "|---" * (len(COLS) + 2) + "|"]
    for r in data["rows"]:
        extra = "–" if r.get("baseline") else _budget_text(r)
        lines.append(_row(f"ours: {r['name']}", r["metrics"], extra))
    paper = PAPER.get(data["family"], {})
    for name, m in paper.get("rows", {}).items():
        lines.append(_row(f"paper: {name}", m, f"paper, {paper['table']} (its full training)"))
    return "\n".join(lines)


def _results_files(out: Path) -> list[tuple[Path, dict]]:
    """Every results JSON in out/ with rows, ordered by family (FAMILIES order), budget (BUDGETS order), seed.
    Files of older versions (no seed key: seed 0) load as they are."""
    found = []
    for path in out.glob("*.json"):
        data = load_results(path)
        if data.get("rows") and "family" in data:
            found.append((path, data))
    fam, bud = list(FAMILIES), list(BUDGETS)

    def order(item):
        d = item[1]
        return (fam.index(d["family"]) if d["family"] in fam else len(fam),
                bud.index(d.get("budget")) if d.get("budget") in bud else len(bud), d.get("seed", 0),
                item[0].name)
    return sorted(found, key=order)


# The row each family's others are measured against, seed by seed (the README's "which differences exceed the
# spread"): real-only for the data families, the full/default setting for the ablations and generator
# variants.
REFERENCE = {"main": "real", "mixing": "real", "map": "real", "losses": "multimodality",
             "ablations": "full model", "clusters": "C=40",
             "futures": "forks where they leave the path (default since 0.9.0)",
             "maps": "fitted maps (default)", "motion": "default"}


def paired(rows: list[dict], ref: list[dict]) -> tuple[str, str]:
    """FDE@4s of `rows` minus the reference row's on each seed both ran ("−0.21 / −0.33"), and whether the two
    rows' seed ranges are apart ("yes": no overlap, each over >= 2 seeds; "no"; "–" below two seeds)."""
    mine = {r["seed"]: r["metrics"]["fde_4s"] for r in rows}
    theirs = {r["seed"]: r["metrics"]["fde_4s"] for r in ref}
    common = sorted(set(mine) & set(theirs))
    if not common:
        return "–", "–"
    diffs = " / ".join(f"{mine[k] - theirs[k]:+.2f}".replace("-", "−") for k in common)
    if len(mine) < 2 or len(theirs) < 2:
        return diffs, "–"
    a, b = list(mine.values()), list(theirs.values())
    return diffs, "yes" if max(a) < min(b) or min(a) > max(b) else "no"


def _spread(v: list[float]) -> str:
    return f"{sum(v) / len(v):.2f} ({min(v):.2f}–{max(v):.2f})" if len(v) > 1 else f"{v[0]:.2f}"


def seed_table(out: Path, family: str = "main", budget: str = "cpu") -> str:
    """Trained (and seeded) rows of one family and budget over every seed in out/: FDE@4s and ADE@4s as mean
    (min–max), the paper's number beside; '' when no row was run with more than one seed."""
    runs: dict[str, list[dict]] = {}
    for _, data in _results_files(out):
        if data["family"] != family or data.get("budget") != budget:
            continue
        for r in data["rows"]:
            if not r.get("baseline") or r.get("seeded"):
                runs.setdefault(r["name"], []).append(r | {"seed": r.get("seed", data.get("seed", 0))})
    if not any(len(v) > 1 for v in runs.values()):
        return ""
    paper = PAPER.get(family, {})
    # generator variants: none
    cite = f"paper ({paper['table']}): FDE / ADE 4s" if "table" in paper else "paper"
    base = REFERENCE.get(family, "")
    head = (f"| method | seeds | FDE 4s mean (min–max) | ADE 4s mean (min–max) | "
            f"FDE 4s − {base or 'reference'}, per seed | ranges apart | {cite} |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for name, rows in runs.items():
        rows = sorted(rows, key=lambda r: r["seed"])
        cells = [_spread([r["metrics"][col] for r in rows]) for col in ("fde_4s", "ade_4s")]
        diffs, apart = paired(rows, runs[base]) if base in runs and name != base else ("–", "–")
        p = paper.get("rows", {}).get(paper.get("match", {}).get(name, ""), {})
        ref = f"{p['fde_4s']:.2f} / {p['ade_4s']:.2f}" if p else "–"
        seeds = ", ".join(str(r["seed"]) for r in rows)
        lines.append(f"| ours: {name} | {seeds} | {cells[0]} | {cells[1]} | {diffs} | {apart} | {ref} |")
    if paper.get("note"):
        lines.append(f"\n{paper['note']}")
    return "\n".join(lines)


def report(out: Path, readme: Path | None = None) -> str:
    """Write out/README.md from every out/*.json: per family and budget the rows over seeds (mean, min–max,
    the paper's number beside), then every file's table. With `readme`, refresh its headline table (the main
    family at the cpu budget) between the markers `<!-- results:main -->` and `<!-- /results:main -->`."""
    if not out.is_dir():
        raise PredictorError(f"-o/--out {out}: no such folder of results JSON")
    files = _results_files(out)
    summaries, sections = [], []
    for family, budget in dict.fromkeys((d["family"], d.get("budget")) for _, d in files):
        seeds = seed_table(out, family, budget)
        if seeds:
            summaries.append(f"## {family} ({budget} budget), over seeds\n\n{seeds}\n")
    for path, data in files:
        hws = [r["hardware"] for r in data["rows"] if "hardware" in r]
        hw = next(iter(hws), {})
        cpus = dict.fromkeys(h.get("cpu") for h in hws)
        ids = {h.get("cpu_id") for h in hws}
        if len(cpus) == 1 and len(ids) == 1 and hw.get("cpu_id"):  # every row names the same generation
            hw = hw | {"cpu": f"{hw['cpu']} ({hw['cpu_id']})"}
        if len(cpus) > 1:  # rows of one file trained on several machines (sessions): name them all
            hw = hw | {"cpu": " / ".join(map(str, cpus)) + " (rows ran on different machines)"}
        load = next((r["load_avg"] for r in data["rows"] if "load_avg" in r), None)
        sections.append(f"## {data['family']} ({data['budget']} budget, seed {data.get('seed', 0)})\n\n"
                        f"KITTI test split, {data['rows'][0]['metrics']['n']} samples, protocol "
                        f"`{data['rows'][0]['protocol']}`, K = 5, metres. Hardware: {hw.get('cpu')}, "
                        f"{hw.get('cores')} cores, GPU {hw.get('gpu')}, torch {hw.get('torch')}"
                        f"{f', load average {load[0]:.1f} at the end of a run' if load else ''}. From "
                        f"`{path.name}`.\n\n{family_table(data)}\n")
    text = ("# Results\n\nGenerated by `python -m predictor.experiments report -o results/` from the JSON "
            "files beside this page; do not edit by hand.\n\n" + "\n".join(summaries + sections))
    write_text_atomic(out / "README.md", text)
    main = out / "main-cpu.json"
    if readme is not None and readme.exists() and main.exists():
        start, end = "<!-- results:main -->", "<!-- /results:main -->"
        body = readme.read_text()
        if start in body and end in body:
            table = family_table(load_results(main))
            seeds = seed_table(out, "main", "cpu")
            if seeds:
                table += ("\n\nOver seeds (the same budget, each seed its own synthetic set and training "
                          "run):\n\n" + seeds)
            body = body[: body.index(start) + len(start)] + "\n" + table + "\n" + body[body.index(end):]
            write_text_atomic(readme, body)
    return text


# ------------------------------------------------------------------------------------------------ CLI
@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("family", type=click.Choice([*FAMILIES, "report"]))
@click.option("--budget", type=click.Choice(list(BUDGETS)), default="cpu", show_default=True,
              help="cpu: width 128, 1500 steps (15-30 min a run on one core of a 2-core Xeon or EPYC, two "
                   "runs "
              "at once); long: width 128, 4x the steps (~100 min), for a 2-core machine; full: paper-size, "
              "for a GPU.")
@click.option("-o", "--out", type=OutputDir(), default=Path("results"), show_default=True,
              help="Where <family>-<budget>.json and README.md go.")
@click.option("--work", type=OutputDir(), default=Path("work"), show_default=True,
              help="Data and run folders (large; not for git).")
@click.option("--kitti", type=InputPath(), envvar="SYNTHTRAJ_KITTI",
              help="MANTRA-format KITTI folder [env SYNTHTRAJ_KITTI].")
@click.option("--seed", "seeds", multiple=True, type=seed_type(SEED32_MAX),
              help="Seed of the runs and their synthetic data "
              f"(0..{SEED32_MAX}; repeatable: the family is run for each in turn) [default: 0].")
@click.option("--only", multiple=True, help="Run only the rows with this name (repeatable).")
@click.option("--steps", type=click.IntRange(1, MAX_STEPS),
              help="Override the budget's optimiser steps per run.")
@click.option("--synthetic", type=click.IntRange(1, MAX_SAMPLES),
              help="Override the budget's synthetic samples.")
@click.option("--threads", type=click.IntRange(1, MAX_THREADS),
              help="Torch CPU threads (default: all cores).")
@click.option("--readme", type=OutputFile(), default=Path("README.md"), show_default=True,
              help="README whose headline table (between <!-- results:main --> markers) is refreshed.")
def main(family, budget, out, work, kitti, seeds, only, steps, synthetic, threads, readme) -> None:
    """Run one experiment family of the paper on KITTI (resumable), or rebuild the report."""
    if family == "report":
        report(out, readme)
        click.echo(f"wrote {out / 'README.md'}")
        return
    if kitti is None or not (Path(kitti) / "kitti_dataset.json").is_file():
        raise PredictorError("--kitti: give the MANTRA-format KITTI folder (or set SYNTHTRAJ_KITTI)")
    b = replace(BUDGETS[budget], steps=steps or BUDGETS[budget].steps,
                synthetic=synthetic or BUDGETS[budget].synthetic, threads=threads or BUDGETS[budget].threads)
    unknown = sorted(set(only) - {r.name for r in FAMILIES[family]})
    if unknown:
        raise PredictorError(f"--only {unknown[0]!r}: no such row in {family} (rows: "
                             f"{', '.join(r.name for r in FAMILIES[family])})")
    set_threads(b.threads)
    for seed in dict.fromkeys(seeds or (0,)):
        run_family(family, b, Path(kitti), work, out, seed, only, readme)


if __name__ == "__main__":
    main(prog_name="python -m predictor.experiments")
