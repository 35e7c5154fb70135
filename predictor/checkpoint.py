"""Checkpoints of `predictor.train`: a flat dict (model, optimizer, config, train_config, epoch, step,
best_metric, metric; `batch` and `rng` in mid-epoch ones), written atomically and read back with checks."""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch

from predictor.errors import PredictorError
from predictor.model import ModelConfig, Predictor
from synthtraj.files import atomic_write

CHECKPOINT_KEYS = ("model", "optimizer", "config", "epoch", "best_metric")


def save_checkpoint(state: dict, path: Path) -> None:
    """torch.save into memory, then one `atomic_write`: a reader never sees half a checkpoint, and a full disk
    is an OSError naming `path` (torch's own writer turns it into a RuntimeError) that leaves no temp file."""
    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(path) as f:
        f.write(buf.getbuffer())


def load_checkpoint(path: str | os.PathLike, device: torch.device | str = "cpu") -> tuple[Predictor, dict]:
    """Model (eval mode, on device) and the raw checkpoint dict; PredictorError naming the file if it is
    missing, not a predictor checkpoint, or its weights do not fit its config."""
    path = Path(path)
    if not path.is_file():
        raise PredictorError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 (any unpickling failure means "not a checkpoint")
        raise PredictorError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CHECKPOINT_KEYS):
        raise PredictorError(f"{path}: not a predictor checkpoint (needs keys {', '.join(CHECKPOINT_KEYS)})")
    try:
        cfg = ModelConfig.from_dict(ckpt["config"])
        model = Predictor(cfg)
        model.load_state_dict(ckpt["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0]
        raise PredictorError(f"{path}: weights do not match the checkpoint's model config ({first})") from None
    return model.to(device).eval(), ckpt
