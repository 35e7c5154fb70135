"""Evaluate a checkpoint or a baseline on test shards with MANTRA's protocol; print the paper's table.

python -m predictor.evaluate --checkpoint runs/NAME/best.pt --shards kitti-test/ [--json m.json] [--png figs/]
python -m predictor.evaluate --baseline cv --shards kitti-test/
python -m predictor.evaluate --baseline linear|kalman|mlp|mlp1 --train-shards kitti-train/ \\
    --shards kitti-test/
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from predictor.baselines import BASELINES, NAMES, fit_baseline
from predictor.checkpoint import load_checkpoint
from predictor.cli import Command, Progress, pick_device, set_threads, use_bf16
from predictor.data import ShardDataset, collate, crop_boxes, trajectories
from predictor.errors import PredictorError
from predictor.guards import cap_to_cpus, check_shard_sets, refuse_inside
from predictor.metrics import MetricAccumulator, evaluate_arrays, format_markdown, format_table
from predictor.model import ModelConfig, Predictor
from synthtraj.options import (
    MAX_THREADS,
    MAX_WORKERS,
    SEED32_MAX,
    InputPath,
    OutputDir,
    OutputFile,
    seed_type,
)
from synthtraj.reports.drawing import (
    CROPS,
    PREDICTIONS,
    SAMPLE_LEGEND,
    View,
    sample_panel,
    sample_title,
    with_legend,
)
from synthtraj.store.files import write_atomic

MAX_BATCH = 65536
MAX_PNGS = 1000


@torch.inference_mode()
def predict(model: Predictor, ds: ShardDataset, batch_size: int = 256, device: torch.device | str = "cpu",
            bf16: bool = False, workers: int = 0, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Predictions (N, K, 40, 2) and first ground-truth futures (N, 40, 2) for every item of ds, metres."""
    device = torch.device(device)
    was_training = model.training
    model.eval()
    loader = DataLoader(ds, batch_size=batch_size, num_workers=workers, collate_fn=collate)
    bar = Progress(len(loader), "eval", progress)
    preds, futures = [], []
    for j, b in enumerate(loader):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(b["past"].to(device), b["crops"].to(device))
        preds.append(out.float().cpu().numpy())
        futures.append(b["futures"][:, 0].numpy())
        bar.update(j + 1)
    model.train(was_training)
    return np.concatenate(preds), np.concatenate(futures)


def evaluate_model(model: Predictor, ds: ShardDataset, **kw) -> dict[str, float]:
    """ADE/FDE at 1–4 s (metres) of the model on ds, MANTRA's best-of-K rule."""
    acc = MetricAccumulator()
    acc.add(*predict(model, ds, **kw))
    return acc.result()


# ------------------------------------------------------------------------------------------------- drawing
VIEW = View.around(half=45, behind=25, ahead=70, ppm=6)  # the window shown around the present, 6 px/m
LEGEND = (*SAMPLE_LEGEND, PREDICTIONS, CROPS)


def draw_sample(labels: np.ndarray, past: np.ndarray, futures: np.ndarray, pred: np.ndarray,
                cfg: ModelConfig | None = None, title: str = "", view: View = VIEW) -> np.ndarray:
    """Fig. 6-style picture, BGR uint8, in synthtraj.reports.drawing's top view (forward up, +x left) and
    colours: map, the model's crop boxes, ground truths (F, 40, 2), K predictions (K, 40, 2), past (20, 2)
    metres, the title (sample id), a scale bar and the legend."""
    panel = sample_panel(labels, past, futures, view, title, pred, crop_boxes(cfg or ModelConfig()))
    return with_legend(panel, LEGEND)


def write_pngs(directory: Path, ds: ShardDataset, pred: np.ndarray, count: int,
               cfg: ModelConfig) -> list[Path]:
    """Draw `count` samples spread over ds into directory/sample_XXXXX.png (each written atomically)."""
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for i in np.unique(np.linspace(0, len(ds) - 1, count).round().astype(int)):
        s = ds.sample(int(i))
        _, data = cv2.imencode(".png", draw_sample(s.map, s.past, s.futures, pred[i], cfg, sample_title(s)))
        path = directory / f"sample_{i:05d}.png"
        write_atomic(path, data.tobytes())
        out.append(path)
    return out


def write_text_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, text)


def tag_groups(ds: ShardDataset, tag: str) -> dict[str, np.ndarray]:
    """Indices of ds's samples per value of sample tag `tag` ("-" where a sample lacks it), values sorted."""
    values = np.array([ds.sample(i).tags.get(tag, "-") for i in range(len(ds))])
    if (values == "-").all():
        raise PredictorError(f"--by-tag {tag}: no sample of the test shards carries this tag")
    return {v: np.flatnonzero(values == v) for v in sorted(set(values.tolist()))}


def _check_args(checkpoint: Path | None, baseline: str | None, shards, train_shards, outputs: dict) -> None:
    """PredictorError for a bad combination of --checkpoint, --baseline and --train-shards, or an output
    (outputs: {option: path or None}) inside an input."""
    if (checkpoint is None) == (baseline is None):
        raise PredictorError("give exactly one of --checkpoint or --baseline")
    if baseline not in (None, "cv") and not train_shards:
        raise PredictorError(f"--baseline {baseline} needs --train-shards (the split it is fitted on)")
    if train_shards and baseline in (None, "cv"):
        fitted = ", ".join(b for b in BASELINES if b != "cv")
        raise PredictorError(f"--train-shards is only for --baseline {fitted}")
    inputs = {"--shards": shards, "--train-shards": train_shards,
              "--checkpoint": [checkpoint] if checkpoint else []}
    for option, out in outputs.items():
        if out is not None:
            refuse_inside(out, option, inputs)


def _baseline_predictions(baseline: str, ds: ShardDataset, train_shards, cfg: ModelConfig, seed: int
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(predictions (N, K, 40, 2), first futures (N, 40, 2)) of a baseline fitted on train_shards (cv: none)
    over ds."""
    past, future = trajectories(ds)
    train = trajectories(ShardDataset(list(train_shards), cfg)) if train_shards else (None, None)
    return fit_baseline(baseline, *train, k=cfg.k, seed=seed).predict(past), future


def _write_outputs(record: dict, rows: dict, ds: ShardDataset, pred: np.ndarray, cfg: ModelConfig,
                   json_path: Path | None, markdown: Path | None, png: Path | None, png_count: int) -> None:
    """--json (the record), --markdown (the table) and --png (pictures of predictions over maps)."""
    if json_path:
        write_text_atomic(json_path, json.dumps(record, indent=2) + "\n")
    if markdown:
        protocols = ", ".join(sorted(set(record["protocol"])))
        write_text_atomic(markdown, f"Protocol {protocols}, {len(ds)} samples, "
                                    f"metres.\n\n{format_markdown(rows)}\n")
    if png:
        paths = write_pngs(png, ds, pred, png_count, cfg)
        click.echo(f"wrote {len(paths)} pictures to {png}/")


# ------------------------------------------------------------------------------------------------- CLI
@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--checkpoint", type=InputPath(), help="A checkpoint written by predictor.train.")
@click.option("--baseline", type=click.Choice(BASELINES),
              help="Evaluate a baseline instead: constant velocity, "
              "least squares, a constant-velocity Kalman filter (noise fitted on --train-shards), "
              "an MLP to K futures (trained on --train-shards with the best-of-K loss) or one to a single "
              "future (mlp1).")
@click.option("--shards", "shards", multiple=True, required=True, type=InputPath(),
              help="Test shard directory (repeatable), e.g. kitti-test/.")
@click.option("--train-shards", multiple=True, type=InputPath(),
              help="Train shards to fit the linear, kalman and mlp baselines on (kitti-train/).")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED32_MAX),
              help="--baseline mlp: weights and batch order.")
@click.option("--batch-size", default=256, show_default=True, type=click.IntRange(1, MAX_BATCH))
@click.option("--limit", type=click.IntRange(min=1), help="Only the first N samples of each directory.")
@click.option("--json", "json_path", type=OutputFile(), help="Also write the metrics as JSON.")
@click.option("--markdown", type=OutputFile(), help="Also write the table as markdown.")
@click.option("--png", type=OutputDir(), help="Draw predictions over maps into this folder.")
@click.option("--png-count", default=8, show_default=True, type=click.IntRange(1, MAX_PNGS),
              help=f"Pictures for --png (1..{MAX_PNGS}).")
@click.option("--by-tag", metavar="TAG",
              help="Also the metrics per value of this sample tag, e.g. zeroed (KITTI "
              "windows MANTRA zeroed: zero past, zero future) or drive.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1 ...")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True,
              help="auto: bf16 autocast on CPUs with AMX and on CUDA, else fp32.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(0, MAX_WORKERS))
@click.option("--threads", type=click.IntRange(1, MAX_THREADS),
              help="Torch CPU threads (default: all cores).")
def main(checkpoint, baseline, shards, train_shards, seed, batch_size, limit, json_path, markdown, png,
         png_count, by_tag, device, precision, workers, threads) -> None:
    """ADE/FDE at 1-4 s of a checkpoint or baseline on test shards (MANTRA's best-of-K protocol)."""
    _check_args(checkpoint, baseline, shards, train_shards, {"--json": json_path, "--markdown": markdown,
                                                              "--png": png})
    set_threads(threads)
    workers = cap_to_cpus(workers, "--workers")
    dev = pick_device(device)
    model, ckpt = (load_checkpoint(checkpoint, dev) if checkpoint else (None, None))
    check_shard_sets({"--shards": shards, "--train-shards": train_shards})
    cfg = model.cfg if model else ModelConfig()
    ds = ShardDataset(list(shards), cfg, limit=limit)
    protocols = ds.protocols()
    groups = tag_groups(ds, by_tag) if by_tag else {}  # checked before the work
    if baseline:
        pred, future = _baseline_predictions(baseline, ds, train_shards, cfg, seed)
        name = NAMES[baseline]
    else:
        pred, future = predict(model, ds, batch_size, dev, use_bf16(precision, dev), workers,
                               progress=sys.stderr.isatty())
        name = f"{checkpoint.parent.name}/{checkpoint.name} (epoch {ckpt['epoch']})"
    acc = MetricAccumulator()
    acc.add(pred, future)
    metrics = acc.result()
    per_value = {v: evaluate_arrays(pred[sel], future[sel]) for v, sel in groups.items()}  # --by-tag
    rows = {name: metrics} | {f"  {by_tag}={v} ({groups[v].size})": m for v, m in per_value.items()}
    click.echo(f"test shards: {', '.join(map(str, shards))}: {len(ds)} samples, protocol "
               f"{', '.join(sorted(set(protocols)))}; K = {pred.shape[1]}, metres")
    click.echo(format_table(rows))
    record = {"method": name, "baseline": baseline, "checkpoint": str(checkpoint) if checkpoint else None,
              "shards": [str(s) for s in shards], "protocol": protocols, "k": int(pred.shape[1]), **metrics}
    if by_tag:
        record["by_tag"] = {by_tag: per_value}
    _write_outputs(record, rows, ds, pred, cfg, json_path, markdown, png, png_count)


if __name__ == "__main__":
    main(prog_name="python -m predictor.evaluate")
