"""Checkpoints of `predictor.train`: a flat dict (model, optimizer, config, train_config, epoch, step,
best_metric, metric; `batch` and `rng` in mid-epoch ones), written atomically and read back with checks.

A checkpoint is the zip archive `torch.save` writes, with the sha256 of every byte before it in the archive's
comment (`predictor-sha256:<hex>`, the last 81 bytes; `torch.load` and zip tools ignore a comment). Loading
checks it first, so a changed byte anywhere (tensors, metadata, the archive's own records) refuses the file,
then refuses non-finite weights or optimiser state. A checkpoint written before the checksum (its archive
ends with an empty comment) still loads, with a one-line note: refusing it would strand every run trained
before, and its weights are still checked.
"""

from __future__ import annotations

import hashlib
import io
import os
import struct
import sys
from pathlib import Path

import torch

from predictor.errors import PredictorError
from predictor.model import ModelConfig, Predictor
from synthtraj.store.files import atomic_write

CHECKPOINT_KEYS = ("model", "optimizer", "config", "epoch", "best_metric")
_TAG = b"predictor-sha256:"
_TRAILER = len(_TAG) + 64  # the archive comment: tag and hex digest
_EOCD = b"PK\x05\x06"  # zip end of central directory record (22 bytes and the comment)


def save_checkpoint(state: dict, path: Path) -> None:
    """torch.save into memory, the sha256 into the archive comment, then one `atomic_write`: a reader never
    sees half a checkpoint, and a full disk is an OSError naming `path` (torch's own writer turns it into a
    RuntimeError) that leaves no temp file. Non-finite weights are a PredictorError, and nothing is written
    (the checkpoint already at `path` stays)."""
    bad = _non_finite(state.get("model", state))
    if bad is not None:
        raise PredictorError(f"{path}: not written, the weights are not finite ({bad} holds NaN or inf): the "
                             "run diverged; the checkpoint before stays")
    buf = io.BytesIO()
    torch.save(state, buf)
    data = bytearray(buf.getbuffer())
    if data[-22:-18] != _EOCD or data[-2:] != b"\0\0":
        raise PredictorError(f"{path}: torch.save wrote an archive this predictor cannot sign")
    data[-2:] = struct.pack("<H", _TRAILER)  # the comment's length
    data += _TAG + hashlib.sha256(data).hexdigest().encode()
    with atomic_write(path) as f:
        f.write(data)


def verified(path: Path, data: bytes) -> bool:
    """True if `data` (the file at `path`) carries a checksum and it holds, False for a file without one
    (written before checksums); PredictorError when it does not hold."""
    if len(data) >= 22 and data[-22:-18] == _EOCD and data[-2:] == b"\0\0":
        return False
    body, tail = data[:-_TRAILER], data[-_TRAILER:]
    if len(data) <= _TRAILER + 22 or not tail.startswith(_TAG):
        raise PredictorError(f"{path}: not a readable checkpoint (no torch archive ends it)")
    if body[-2:] != struct.pack("<H", _TRAILER) or body[-22:-18] != _EOCD or \
            hashlib.sha256(body).hexdigest().encode() != tail[len(_TAG):]:
        raise PredictorError(f"{path}: checksum mismatch, the checkpoint is damaged (changed or truncated)")
    return True


def _non_finite(tree, prefix: str = "") -> str | None:
    """Name of the first floating-point tensor in a nested dict/list holding NaN or inf, else None."""
    if isinstance(tree, torch.Tensor):
        return prefix if tree.is_floating_point() and not torch.isfinite(tree).all() else None
    items = (tree.items() if isinstance(tree, dict)
             else enumerate(tree) if isinstance(tree, (list, tuple)) else ())
    for k, v in items:
        bad = _non_finite(v, f"{prefix}.{k}" if prefix else str(k))
        if bad is not None:
            return bad
    return None


def load_checkpoint(path: str | os.PathLike, device: torch.device | str = "cpu") -> tuple[Predictor, dict]:
    """Model (eval mode, on device) and the raw checkpoint dict; PredictorError naming the file if it is
    missing, damaged (checksum), not a predictor checkpoint, holds non-finite weights or optimiser state, or
    its weights do not fit its config."""
    path = Path(path)
    if not path.is_file():
        raise PredictorError(f"{path}: no such checkpoint")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PredictorError(f"{path}: cannot read the checkpoint ({e.strerror or e})") from None
    signed = verified(path, data)
    try:
        ckpt = torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 (any unpickling failure means "not a checkpoint")
        raise PredictorError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CHECKPOINT_KEYS):
        raise PredictorError(f"{path}: not a predictor checkpoint (needs keys {', '.join(CHECKPOINT_KEYS)})")
    bad = _non_finite({"model": ckpt["model"], "optimizer": ckpt["optimizer"]})
    if bad is not None:
        raise PredictorError(f"{path}: non-finite values (NaN or inf) in {bad}; "
                             "the run that wrote it diverged")
    try:
        cfg = ModelConfig.from_dict(ckpt["config"])
        model = Predictor(cfg)
        model.load_state_dict(ckpt["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0]
        raise PredictorError(f"{path}: weights do not match the checkpoint's model config "
                             f"({first})") from None
    if not signed:
        print(f"note: {path}: a checkpoint without a checksum (written before checkpoints carried one): its "
              "bytes are not verified", file=sys.stderr)
    return model.to(device).eval(), ckpt
