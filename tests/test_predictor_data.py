"""Dataset over tiny shard dirs, crops, padding collate, balanced sampler; `make_shards` is shared by the
other predictor tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from predictor.data import (
    BalancedBatchSampler,
    ShardDataset,
    collate,
    crop_boxes,
    cut_crops,
    mirror,
)
from predictor.model import ModelConfig
from synthtraj.errors import ShardError
from synthtraj.store.sample import Sample
from synthtraj.store.shards import ShardWriter


def toy_sample(i: int, rng: np.random.Generator, source: str, n_futures: int | None) -> Sample:
    """A vehicle at speed v along +y on a straight road; futures bend by a few curvatures."""
    v = rng.uniform(0.3, 1.5)  # metres per step
    past = np.zeros((20, 2), np.float32)
    past[:, 1] = np.arange(-19, 1) * v
    n = n_futures or int(rng.integers(1, 6))
    t = np.arange(1, 41)
    futures = np.zeros((n, 40, 2), np.float32)
    for k in range(n):
        bend = (k - n // 2) * 0.004 * v
        futures[k, :, 0] = bend * t**2
        futures[k, :, 1] = v * t
    labels = np.zeros((360, 360), np.uint8)
    labels[:, 168:192] = 1
    labels[:, 164:168] = 2
    tags = {"protocol": "mantra"} if source == "kitti" else {}
    return Sample(index=i, source=source, map=labels, past=past, futures=futures, tags=tags)


def make_shards(directory: Path, n: int, source: str = "synthetic", seed: int = 0,
                n_futures: int | None = None, shard_size: int = 7) -> Path:
    """Write n toy samples into a shard directory (several shards) and return it."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    meta = {"protocol": "mantra"} if source == "kitti" else {"generator": "toy"}
    with ShardWriter(directory, shard_size=shard_size, metadata=meta) as w:
        for i in range(n):
            w.write(toy_sample(i, rng, source, n_futures))
    return directory


def test_crops_are_left_straight_right_in_front():
    cfg = ModelConfig(crop=96, crop_shift=48, crop_back=8)
    labels = np.zeros((360, 360), np.uint8)
    labels[200, 180] = 1  # 10 m ahead on the axis
    labels[200, 130] = 2  # 10 m ahead, 25 m to the left (-x)
    labels[170, 180] = 1  # 5 m behind: outside every crop
    crops = cut_crops(labels, cfg)
    assert crops.shape == (3, cfg.crop, cfg.crop + 1) and crops.dtype == np.uint8
    (r0, _, lc0, _), (_, _, sc0, _), (_, _, rc0, _) = crop_boxes(cfg)
    assert crops[1, 200 - r0, 180 - sc0] == 1  # straight sees the point ahead
    assert crops[0, 200 - r0, 130 - lc0] == 2  # left sees the left point
    assert (crops[2] == 2).sum() == 0  # right does not
    # straight and left both see (200,180); nothing from behind
    assert crops[..., :cfg.crop].sum() == 1 + 1 + 2
    assert lc0 < sc0 < rc0


def test_crops_outside_the_map_are_background():
    cfg = ModelConfig(crop=96, crop_shift=250, crop_back=8)
    crops = cut_crops(np.ones((360, 360), np.uint8), cfg)
    assert crops[0].max() == 0 and crops[1].min() == 1  # the left box lies entirely off the map


def test_dataset_items_collate_and_workers(tmp_path):
    d = make_shards(tmp_path / "syn", 20)
    ds = ShardDataset(d)
    assert len(ds) == 20 and not ds.real.any()
    it = ds[3]
    assert it["futures"].shape == (5, 40, 2) and it["mask"].dtype == bool and it["mask"][0]
    n = int(it["mask"].sum())
    assert np.all(it["futures"][n:] == 0)
    np.testing.assert_array_equal(it["futures"][:n], ds.sample(3).futures)
    serial = [collate([ds[i] for i in range(j, min(j + 8, 20))]) for j in range(0, 20, 8)]
    loader = DataLoader(ds, batch_size=8, num_workers=2, collate_fn=collate)
    for a, b in zip(serial, loader):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k
    assert serial[0]["crops"].shape == (8, 3, 120, 121) and serial[0]["crops"].dtype == torch.uint8


def test_several_dirs_and_limit(tmp_path):
    syn = make_shards(tmp_path / "syn", 15)
    real = make_shards(tmp_path / "real", 9, source="kitti", n_futures=1)
    ds = ShardDataset([syn, real], limit=10)
    assert len(ds) == 19
    assert ds.real.tolist() == [False] * 10 + [True] * 9
    assert ds[12]["real"] and ds[12]["mask"].tolist() == [True, False, False, False, False]
    assert ds.protocols() == ["synthetic", "mantra"]


def test_bad_dirs_are_shard_errors(tmp_path):
    with pytest.raises(ShardError, match="nope"):
        ShardDataset(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with ShardWriter(empty, metadata={}):
        pass
    with pytest.raises(ShardError, match="no samples"):
        ShardDataset(empty)


def test_balanced_sampler_keeps_the_ratio_in_every_batch():
    real = np.array([True] * 10 + [False] * 37)
    s = BalancedBatchSampler(real, batch_size=8, seed=3)
    batches = list(s)
    assert len(batches) == len(s) == 10  # 37 synthetic / 4 per batch -> 10 batches
    for b in batches:
        assert len(b) == 8 and real[b].sum() == 4
    syn_seen = {i for b in batches for i in b if not real[i]}
    assert syn_seen == set(range(10, 47))  # the larger group is covered once per epoch
    assert batches == list(BalancedBatchSampler(real, batch_size=8, seed=3))  # seeded
    s.set_epoch(1)
    assert list(s) != batches


def test_balanced_sampler_real_share_sets_the_real_count_of_every_batch():
    real = np.array([True] * 40 + [False] * 60)
    for share, n_real in [(0.75, 6), (0.5, 4), (0.3, 2), (0.01, 1), (0.99, 7)]:  # floor, at least one of each
        batches = list(BalancedBatchSampler(real, batch_size=8, seed=1, real_share=share))
        assert {int(real[b].sum()) for b in batches} == {n_real}, share
        assert all(len(b) == 8 for b in batches)
    assert (list(BalancedBatchSampler(real, 7, seed=2))
            == list(BalancedBatchSampler(real, 7, seed=2, real_share=0.5)))
    # batch_size // 2, as before
    assert {int(real[b].sum()) for b in BalancedBatchSampler(real, 7, seed=2)} == {3}
    for bad in (0.0, 1.0, -0.5, float("nan")):
        with pytest.raises(ShardError, match="--real-share"):
            BalancedBatchSampler(real, 8, real_share=bad)


def test_balanced_sampler_splits_batches_between_ranks():
    real = np.array([True] * 30 + [False] * 30)
    ranks = [list(BalancedBatchSampler(real, 6, seed=0, rank=r, world=2)) for r in range(2)]
    assert len(ranks[0]) == len(ranks[1]) == 5
    flat = [i for r in ranks for b in r for i in b]
    assert len(set(flat)) == len(flat) == 60  # disjoint: together one pass over every sample
    with pytest.raises(ShardError, match="both real"):
        BalancedBatchSampler(np.ones(5, bool), 4)


def test_mirror_equals_cropping_the_mirrored_map():
    cfg = ModelConfig()
    rng = np.random.default_rng(0)
    full = rng.integers(0, 3, (2, 360, 360), dtype=np.uint8)
    crops = torch.from_numpy(np.stack([cut_crops(m, cfg) for m in full]))
    past = torch.from_numpy(rng.normal(size=(2, 20, 2)).astype(np.float32))
    fut = torch.from_numpy(rng.normal(size=(2, 5, 40, 2)).astype(np.float32))
    flip = torch.tensor([True, False])
    p, c, f = mirror(past, crops, fut, flip)
    mirrored = np.zeros_like(full[0])
    mirrored[:, 1:] = full[0][:, :0:-1]  # x -> -x: column c <- column 360 - c (column 0 <- outside)
    s = cfg.crop
    assert torch.equal(c[0, ..., :s], torch.from_numpy(cut_crops(mirrored, cfg))[..., :s])
    assert torch.equal(c[1], crops[1])
    assert torch.equal(p[0, :, 0], -past[0, :, 0]) and torch.equal(p[0, :, 1], past[0, :, 1])
    assert torch.equal(f[0, ..., 0], -fut[0, ..., 0])
    assert torch.equal(p[1], past[1]) and torch.equal(f[1], fut[1])


@pytest.mark.parametrize("x", [3.0, -3.0, 12.5, -20.0, 25.0])
def test_mirror_keeps_map_and_trajectory_in_line_in_every_crop(x):
    """A road column and a trajectory at x metres are both at -x after mirroring, in each crop that sees
    them."""
    cfg = ModelConfig()
    labels = np.zeros((360, 360), np.uint8)
    col = 180 + round(2 * x)  # the pixel whose centre is x (canonical frame: column 180 + 2x)
    labels[:, col] = 1
    crops = torch.from_numpy(cut_crops(labels, cfg))[None]
    past = torch.zeros(1, 20, 2)
    past[..., 0] = x
    fut = torch.zeros(1, 5, 40, 2)
    fut[..., 0] = x
    p, c, f = mirror(past, crops, fut, torch.tensor([True]))
    assert torch.all(p[..., 0] == -x) and torch.all(f[..., 0] == -x)
    s = cfg.crop
    seen = 0
    for (r0, r1, c0, c1), crop in zip(crop_boxes(cfg), c[0, ..., :s]):
        cols = torch.nonzero(crop.any(0)).flatten().numpy() + c0  # map columns of the road in this crop
        want = 180 + round(-2 * x)
        if c0 <= want < c1:
            assert cols.tolist() == [want], (x, c0, cols)
            seen += 1
        else:
            assert cols.size == 0
    assert seen >= 1
