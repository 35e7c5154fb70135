"""On-the-fly synthetic training data: samples generated inside the DataLoader workers, new ones every epoch.

Epoch e of a stream seeded S draws samples 0..per_epoch-1 of the generator run `run_seed(S, e)` (with its
own trajectory bank), so epoch 0 holds exactly the samples `synthtraj generate --seed S` writes, and every
later epoch is a fresh run: the training set is as large as the epochs make it. Items are built by
`predictor.data.make_item`, as ShardDataset's (crops, past, futures, mask, real, index), and the stream mixes
with real shard directories: `mix="balanced"` gives every batch half real, half synthetic
(BalancedBatchSampler, the same batches as `--mix balanced` over shards), `mix="none"` shuffles shard and
generated items together.

Which items a process generates depends only on (seed, epoch, rank, worker): the epoch's batches are fixed by
(seed, epoch), rank r takes batches r, r + world, ..., and DataLoader worker w of W takes every W-th of those.

    stream = SyntheticStream(per_epoch=16000, batch_size=64, shards=ShardDataset("kitti-train/"),
                             mix="balanced")
    loader = DataLoader(stream, batch_size=64, num_workers=4, collate_fn=collate, drop_last=True)
    for epoch in range(10):
        stream.set_epoch(epoch)  # workers are re-created each epoch (not persistent), so they see it
        for batch in loader: ...
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from predictor.data import BalancedBatchSampler, ShardDataset, collate, make_item
from predictor.errors import PredictorError
from predictor.model import ModelConfig
from synthtraj.generator.chain import MarkovChain, default_chain
from synthtraj.generator.samples import GeneratorConfig, build_samples, generate_sample

EPOCH_STRIDE = 1 << 32  # generator run of epoch e: seed + e * EPOCH_STRIDE (seeds below it never collide)


def run_seed(seed: int, epoch: int) -> int:
    """The generator run seed of `epoch` for stream seed `seed` (epoch 0: `seed` itself)."""
    return seed + epoch * EPOCH_STRIDE


class GeneratedSamples(Dataset):
    """Samples 0..n-1 of generator run `seed`, generated on access; item i is `make_item`'s format (the same
    as a ShardDataset item). `prefetch(indices)` builds a batch of samples in one vectorised call (2-3x
    cheaper per sample); the next accesses take them from there."""

    def __init__(self, n: int, cfg: ModelConfig | None = None, seed: int = 0,
                 config: GeneratorConfig | None = None, chain: MarkovChain | None = None):
        self.n, self.seed = n, seed
        self.real = np.zeros(n, bool)  # (n,) bool, as ShardDataset.real: none is a KITTI sample
        self.cfg = cfg or ModelConfig()
        self.config = config or GeneratorConfig()
        self.chain = chain or default_chain()
        self.ready: dict = {}  # index -> Sample built by prefetch, taken by the next access

    def __len__(self) -> int:
        return self.n

    def prefetch(self, indices: list[int]) -> None:
        """Build samples `indices` together (the same samples as one by one)."""
        if indices:
            self.ready = {s.index: s for s, _ in build_samples(self.config, self.chain, self.seed, indices)}

    def protocols(self) -> list[str]:
        return ["synthetic"]

    def sample(self, i: int):
        s = self.ready.pop(int(i), None)
        return s if s is not None else generate_sample(self.config, self.chain, self.seed, int(i))

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.n:
            raise IndexError(i)
        return make_item(self.sample(i), self.cfg, i)


class SyntheticStream(IterableDataset):
    """`per_epoch` fresh synthetic samples per epoch (over all ranks), optionally mixed with `shards`.

    Index space of an epoch: 0..R-1 are the items of `shards` (R = len(shards), 0 without), R..R+per_epoch-1
    the epoch's generated samples. len() is this rank's items per epoch, a whole number of batches.
    """

    def __init__(self, per_epoch: int, batch_size: int, cfg: ModelConfig | None = None, seed: int = 0,
                 shards: ShardDataset | None = None, mix: str = "none", rank: int = 0, world: int = 1,
                 config: GeneratorConfig | None = None, chain: MarkovChain | None = None,
                 real_share: float = 0.5):
        if per_epoch < 1:
            raise PredictorError(f"--synthetic-per-epoch must be >= 1, got {per_epoch}")
        if batch_size < 1:
            raise PredictorError(f"--batch-size must be >= 1, got {batch_size}")
        if not 0 <= seed < EPOCH_STRIDE:
            raise PredictorError(f"--seed must be in 0..{EPOCH_STRIDE - 1} with --synthetic on-the-fly, "
                                 f"got {seed}")
        if mix not in ("none", "balanced"):
            raise PredictorError(f"--mix must be none or balanced, got {mix!r}")
        self.per_epoch, self.batch_size, self.seed, self.mix = per_epoch, batch_size, seed, mix
        self.cfg = cfg or ModelConfig()
        self.config = config or GeneratorConfig()
        self.config.validate()
        self.chain = chain or default_chain()
        self.shards, self.rank, self.world, self.epoch = shards, rank, world, 0
        self.skip = 0  # this rank's first batches of the epoch left out (a mid-epoch resume)
        self.n_shards = len(shards) if shards is not None else 0
        self.real = np.concatenate([shards.real if shards is not None else np.zeros(0, bool),
                                    np.zeros(per_epoch, bool)])  # (R + per_epoch,) bool
        if mix == "balanced":
            self.sampler = BalancedBatchSampler(self.real, batch_size, seed, rank, world, real_share)
            self.n_batches = len(self.sampler)
        else:
            total = len(self.real) // batch_size
            self.n_batches = total // world
        if self.n_batches == 0:
            raise PredictorError(f"--synthetic-per-epoch {per_epoch}: fewer samples than one batch of "
                                 f"{batch_size} per process ({world} processes)")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n_batches * self.batch_size

    def batches(self) -> list[list[int]]:
        """This rank's batches of the current epoch, as lists of epoch indices, less the first `skip`."""
        if self.mix == "balanced":
            self.sampler.set_epoch(self.epoch)
            return list(self.sampler)[self.skip:]
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.real))
        batches = order[: self.n_batches * self.world * self.batch_size].reshape(-1, self.batch_size)
        return batches[self.rank :: self.world].tolist()[self.skip:]

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        generated = GeneratedSamples(self.per_epoch, self.cfg, run_seed(self.seed, self.epoch), self.config,
                                     self.chain)
        for b, batch in enumerate(self.batches()):
            if b % n_workers != worker:
                continue
            generated.prefetch(sorted({j - self.n_shards for j in batch if j >= self.n_shards}))
            for j in batch:
                item = self.shards[j] if j < self.n_shards else generated[j - self.n_shards]
                item["index"] = j
                yield item


def stream_loader(cfg, model_cfg: ModelConfig, shards: ShardDataset | None = None, rank: int = 0,
                  world: int = 1) -> tuple[SyntheticStream, DataLoader]:
    """The training stream and its DataLoader for a predictor.train TrainConfig with --synthetic on-the-fly:
    `shards` (the --shards directories, if any) mixed in by --mix, `cfg.synthetic_per_epoch` generated samples
    an epoch."""
    stream = SyntheticStream(cfg.synthetic_per_epoch, cfg.batch_size, model_cfg, cfg.seed, shards, cfg.mix,
                             rank, world, real_share=cfg.real_share)
    loader = DataLoader(stream, batch_size=cfg.batch_size, num_workers=cfg.workers, collate_fn=collate,
                        drop_last=True, persistent_workers=False)  # re-created per epoch: they see set_epoch
    return stream, loader
