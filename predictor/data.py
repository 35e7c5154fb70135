"""Shards as a map-style torch Dataset, the padding collate, the chunk-aware shuffle (the training order:
each compressed chunk is decoded once per epoch, so shuffled reading runs at sequential speed) and the
balanced real:synthetic batch sampler.

The model's three input crops are cut here (`cut_crops`), once, from the geometry in `ModelConfig`:
square crops of `crop` px in front of the vehicle (rows from 180 - crop_back, increasing rows = forward),
centred on the vehicle's column (straight) and shifted by -crop_shift (left, towards -x) and +crop_shift
(right). Each crop carries one spare column on its right (S + 1 wide; the model reads the first S) so that
a left-right mirror stays exact: x -> -x maps map column c to 360 - c (pixel centres at 180 + 2x), which
needs the column just right of each box. Items stay uint8 so workers ship 29 KB per sample instead of a float
one-hot map.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from predictor.model import ModelConfig
from synthtraj.errors import ShardError
from synthtraj.store.shards import ShardReader

MAX_FUTURES = 5
CENTRE = 180  # pixel of the present in the 360 × 360 map


def is_real(source: str) -> bool:
    """A sample is real unless synthtraj generated it: kitti, av2 or any converted dataset's name."""
    return source != "synthetic"


def crop_boxes(cfg: ModelConfig) -> list[tuple[int, int, int, int]]:
    """(row0, row1, col0, col1) of the left, straight and right crops in the 360 × 360 map."""
    r0 = CENTRE - cfg.crop_back
    c0 = CENTRE - cfg.crop // 2
    return [(r0, r0 + cfg.crop, c0 + d, c0 + d + cfg.crop) for d in (-cfg.crop_shift, 0, cfg.crop_shift)]


def cut_crops(labels: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """Map (360, 360) uint8 -> crops (3, S, S + 1) uint8 (left, straight, right; each box of `crop_boxes`
    plus the spare column right of it, for `mirror`); outside the map is 0."""
    s = cfg.crop
    pad = max(0, s + cfg.crop_shift + 1)  # enough for any box that leaves the map
    out = np.empty((3, s, s + 1), np.uint8)
    padded = None
    for i, (r0, r1, c0, c1) in enumerate(crop_boxes(cfg)):
        c1 += 1  # the spare column
        if r0 >= 0 and c0 >= 0 and r1 <= labels.shape[0] and c1 <= labels.shape[1]:
            out[i] = labels[r0:r1, c0:c1]
        else:
            if padded is None:
                padded = np.pad(labels, pad)
            out[i] = padded[r0 + pad:r1 + pad, c0 + pad:c1 + pad]
    return out


class ShardDataset(Dataset):
    """Samples of one or more shard directories, in order; item i is a dict of numpy arrays:

    crops (3, S, S + 1) uint8 (see `cut_crops`), past (20, 2) float32 m, futures (5, 40, 2) float32 m (zero
    padded), mask (5,) bool (real futures), real bool (a real sample: any source but "synthetic", e.g. kitti,
    av2), index int (position in this dataset). Each directory is one source (all synthetic or all of one real
    set); `limit` keeps the first samples of each.
    Safe with DataLoader workers: each process opens its own shard files (ShardReader is fork-aware).
    Every shard is checked against its manifest's sha256 on first open; `verify=False` skips that check
    (the chunks' zstd checksums are still checked on every decode).
    """

    def __init__(self, dirs: str | os.PathLike | Sequence[str | os.PathLike], cfg: ModelConfig | None = None,
                 limit: int | None = None, verify: bool = True):
        dirs = [dirs] if isinstance(dirs, (str, os.PathLike)) else list(dirs)
        if not dirs:
            raise ShardError("no shard directory given")
        self.cfg = cfg or ModelConfig()
        self.dirs = [str(d) for d in dirs]
        self.readers = [ShardReader(d, verify=verify) for d in dirs]
        self.sizes = []
        for d, r in zip(self.dirs, self.readers):
            if len(r) == 0:
                raise ShardError(f"{d}: shard directory holds no samples")
            self.sizes.append(len(r) if limit is None else min(limit, len(r)))
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.sources = [r[0].source for r in self.readers]  # one source per directory
        self.real = np.concatenate([np.full(n, is_real(s)) for n, s in zip(self.sizes, self.sources)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def protocols(self) -> list[str]:
        """Per directory: the protocol (`mantra` / `clean`) a real set was converted with, or its source."""
        out = []
        for d, r, src in zip(self.dirs, self.readers, self.sources):
            meta = r.manifest.get("metadata", {})
            proto = meta.get("protocol") or r[0].tags.get("protocol")
            out.append(str(proto) if proto else src)
        return out

    def name(self, i: int) -> str:
        """Item i as `DIR sample N`, N the sample's index in its directory (for messages)."""
        d = int(np.searchsorted(self.offsets, i, side="right")) - 1
        return f"{self.dirs[d]} sample {self.readers[d].locate(int(i - self.offsets[d]))[1]}"

    def sample(self, i: int):
        """The synthtraj Sample behind item i (with its full map, for drawing)."""
        d = int(np.searchsorted(self.offsets, i, side="right")) - 1
        return self.readers[d][int(i - self.offsets[d])]

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return make_item(self.sample(i), self.cfg, i)


def make_item(s, cfg: ModelConfig, index: int) -> dict:
    """A synthtraj Sample as a training item (the format of `ShardDataset`'s items, for any sample source):
    crops (3, S, S + 1) uint8, past (20, 2) float32 m, futures (5, 40, 2) float32 m zero padded, mask (5,)
    bool, real bool, index int."""
    n = min(len(s.futures), MAX_FUTURES)
    futures = np.zeros((MAX_FUTURES, s.futures.shape[1], 2), np.float32)
    futures[:n] = s.futures[:MAX_FUTURES]
    mask = np.arange(MAX_FUTURES) < n
    return {"crops": cut_crops(s.map, cfg), "past": s.past.astype(np.float32), "futures": futures,
            "mask": mask, "real": is_real(s.source), "index": int(index)}


def trajectories(ds, indices=None) -> tuple[np.ndarray, np.ndarray]:
    """Past (N, 20, 2) and first ground-truth future (N, 40, 2) of items `indices` (default: all, in order)
    of ds (anything with `sample(i)` and len), read sequentially (no maps are cropped)."""
    samples = [ds.sample(int(i)) for i in (range(len(ds)) if indices is None else indices)]
    return (np.stack([s.past for s in samples]).astype(np.float32),
            np.stack([s.futures[0] for s in samples]).astype(np.float32))


def collate(items: list[dict]) -> dict[str, torch.Tensor]:
    """Stack items (already padded to 5 futures) into a batch of tensors, one np.stack per field."""
    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


class BalancedBatchSampler(Sampler[list[int]]):
    """Batches with a fixed share of real samples, the rest synthetic (real gets
    `floor(batch_size * real_share)`, at least one of each; 0.5: half and half, `batch_size // 2` real).

    An epoch covers the larger group once; the smaller one is reshuffled and repeated as needed (the paper
    mixes ≈16k synthetic with ≈8.6k real). Seeded by (seed, epoch) via `set_epoch`; with `world` > 1, rank r
    takes batches r, r + world, … so every rank gets the same number of batches.
    """

    def __init__(self, real: np.ndarray, batch_size: int, seed: int = 0, rank: int = 0, world: int = 1,
                 real_share: float = 0.5):
        self.real_idx = np.flatnonzero(real)
        self.syn_idx = np.flatnonzero(~np.asarray(real, bool))
        if len(self.real_idx) == 0 or len(self.syn_idx) == 0:
            raise ShardError("--mix balanced needs both real "
                             "(kitti, av2, ...) and synthetic shard directories")
        if batch_size < 2:
            raise ShardError(f"--mix balanced needs --batch-size >= 2, got {batch_size}")
        if not 0 < real_share < 1:
            raise ShardError(f"--real-share must be in (0, 1), got {real_share}")
        n_real = min(max(int(batch_size * real_share), 1), batch_size - 1)
        self.n_real, self.n_syn = n_real, batch_size - n_real
        self.batch_size, self.share = batch_size, real_share
        self.seed, self.rank, self.world, self.epoch = seed, rank, world, 0
        self.total = max(math.ceil(len(self.real_idx) / self.n_real),
                         math.ceil(len(self.syn_idx) / self.n_syn))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.total // self.world

    def __iter__(self) -> Iterator[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])

        def stream(idx: np.ndarray, n: int) -> np.ndarray:  # n indices, reshuffled per pass (n = 0: none)
            reps = math.ceil(n / len(idx))
            return np.concatenate([idx[:0]] + [rng.permutation(idx) for _ in range(reps)])[:n]

        n_real = np.full(self.total, self.n_real)
        real = np.split(stream(self.real_idx, int(n_real.sum())), np.cumsum(n_real)[:-1])
        n_syn = self.batch_size - n_real
        syn = np.split(stream(self.syn_idx, int(n_syn.sum())), np.cumsum(n_syn)[:-1])
        for b in range(self.rank, len(self) * self.world, self.world):
            yield rng.permutation(np.concatenate([real[b], syn[b]])).tolist()


def mirror(past: torch.Tensor, crops: torch.Tensor, futures: torch.Tensor, flip: torch.Tensor):
    """Left-right mirror the samples where `flip` (B,) bool is set: x -> -x for past (B, 20, 2) and futures
    (B, F, 40, 2), metres; crops (B, 3, S, S + 1) flipped column-wise, the left and right crops swapping
    places.

    x -> -x maps map column c to 360 - c. Box [a, a + S) of the mirrored map is columns a + S .. a + 1 of the
    original, reversed: the first S columns of the flipped S + 1 wide crop of the mirror box (the left and
    right boxes mirror onto each other, the straight one onto itself)."""
    sign = torch.where(flip, -1.0, 1.0).to(past.dtype)
    past = torch.stack([past[..., 0] * sign[:, None], past[..., 1]], dim=-1)
    futures = torch.stack([futures[..., 0] * sign[:, None, None], futures[..., 1]], dim=-1)
    crops = torch.where(flip[:, None, None, None], crops.flip(-1)[:, [2, 1, 0]], crops)
    return past, crops, futures
