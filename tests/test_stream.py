"""On-the-fly stream: the same items as shards of the same run, new samples each epoch, deterministic per
(seed, epoch, rank, worker), any worker count gives the same batches, balanced mixing with real shards."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_predictor_data import make_shards
from torch.utils.data import DataLoader

from predictor.cli import PredictorError
from predictor.data import ShardDataset, collate
from predictor.model import ModelConfig
from predictor.stream import GeneratedSamples, SyntheticStream, run_seed
from synthtraj.generator.chain import default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.samples import GeneratorConfig

CFG = ModelConfig(width=8)


def same_item(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def test_generated_items_are_the_shard_items_of_the_same_run(tmp_path):
    generate_dataset(tmp_path / "syn", 6, GeneratorConfig(), default_chain(), seed=5, shard_size=4, workers=1)
    shards, generated = ShardDataset(tmp_path / "syn", CFG), GeneratedSamples(6, CFG, seed=5)
    assert len(generated) == 6 and generated.protocols() == ["synthetic"] and not generated.real.any()
    for i in range(6):
        assert same_item(generated[i], shards[i]), i  # one by one
    generated.prefetch([5, 1, 2])
    assert set(generated.ready) == {1, 2, 5}
    for i in (2, 5, 1):
        assert same_item(generated[i], shards[i]), i  # built together
    assert not generated.ready
    assert generated[0]["crops"].shape == (3, CFG.crop, CFG.crop + 1)
    assert generated[0]["futures"].shape == (5, 40, 2)


def indices(stream: SyntheticStream) -> list[int]:
    return [int(it["index"]) for it in stream]


def test_epochs_are_new_and_reproducible():
    stream = SyntheticStream(per_epoch=8, batch_size=4, cfg=CFG, seed=3)
    assert len(stream) == 8
    epoch0 = list(stream)
    assert sorted(indices(stream)) == list(range(8))  # every generated sample of the epoch once
    again = list(SyntheticStream(per_epoch=8, batch_size=4, cfg=CFG, seed=3))
    assert all(same_item(a, b) for a, b in zip(epoch0, again))  # same (seed, epoch): same items, same order
    stream.set_epoch(1)
    epoch1 = list(stream)
    assert len(epoch1) == 8
    pasts0 = {it["past"].tobytes() for it in epoch0}
    assert not pasts0 & {it["past"].tobytes() for it in epoch1}  # fresh samples
    # epoch 1 is generator run run_seed(3, 1), sample (index) by sample
    run1 = GeneratedSamples(8, CFG, seed=run_seed(3, 1))
    assert all(same_item(it, run1[it["index"]]) for it in epoch1)
    other = list(SyntheticStream(per_epoch=8, batch_size=4, cfg=CFG, seed=4))
    assert not pasts0 & {it["past"].tobytes() for it in other}


def test_ranks_split_an_epoch():
    parts = [indices(SyntheticStream(per_epoch=12, batch_size=3, cfg=CFG, seed=0, rank=r, world=2))
             for r in range(2)]
    assert len(parts[0]) == len(parts[1]) == 6
    assert sorted(parts[0] + parts[1]) == list(range(12))


def batches(stream: SyntheticStream, workers: int) -> list[dict[str, torch.Tensor]]:
    loader = DataLoader(stream, batch_size=stream.batch_size, num_workers=workers, collate_fn=collate,
                        drop_last=True)
    assert len(loader) == len(stream) // stream.batch_size
    return list(loader)


def test_any_worker_count_gives_the_same_batches():
    stream = SyntheticStream(per_epoch=12, batch_size=3, cfg=CFG, seed=1)
    stream.set_epoch(2)  # seen by the workers, which are created at iteration
    one, two = batches(stream, 0), batches(stream, 2)
    assert len(one) == len(two) == 4
    for a, b in zip(one, two):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert not one[0]["real"].any() and one[0]["crops"].dtype == torch.uint8


def test_balanced_mix_with_real_shards(tmp_path):
    real = ShardDataset(make_shards(tmp_path / "kitti", 10, source="kitti"), CFG)
    stream = SyntheticStream(per_epoch=16, batch_size=4, cfg=CFG, seed=0, shards=real, mix="balanced")
    assert len(stream) == 32  # 8 batches of 2 + 2: the 16 synthetic samples once, the 10 real ones repeated
    out = batches(stream, 2)
    assert len(out) == 8
    for b in out:
        assert int(b["real"].sum()) == 2  # half real, half synthetic in every batch
        assert bool((b["index"][b["real"]] < 10).all()) and bool((b["index"][~b["real"]] >= 10).all())
    syn = torch.cat([b["index"][~b["real"]] for b in out])
    assert sorted(syn.tolist()) == list(range(10, 26))
    # --mix none: shard and generated items shuffled together, each once
    plain = SyntheticStream(per_epoch=6, batch_size=4, cfg=CFG, seed=0, shards=real)
    items = list(plain)
    assert sorted(int(it["index"]) for it in items) == list(range(16))
    assert [bool(it["real"]) for it in items] == [int(it["index"]) < 10 for it in items]


def test_bad_arguments(tmp_path):
    for kwargs, word in [({"per_epoch": 0}, "--synthetic-per-epoch"), ({"per_epoch": 3}, "one batch"),
                         ({"seed": -1}, "--seed"), ({"mix": "half"}, "--mix")]:
        with pytest.raises(PredictorError, match=word):
            SyntheticStream(**{"per_epoch": 8, "batch_size": 4, "cfg": CFG, **kwargs})
    with pytest.raises(Exception, match="needs both real"):  # balanced without any real shard
        SyntheticStream(per_epoch=8, batch_size=4, cfg=CFG, mix="balanced")


def test_train_with_on_the_fly_stream(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from predictor import train

    def conf(name: str, per_epoch: int) -> list:
        path = tmp_path / f"{name}.toml"
        path.write_text(f'[train]\nprecision = "fp32"\nsynthetic = "on-the-fly"\nsynthetic_per_epoch = '
                        f'{per_epoch}\n')
        return ["--config", path]

    fast = ["--width", "8", "--batch-size", "4", "--threads", "1"]
    out = tmp_path / "syn"
    args = ["-o", out, *conf("c8", 8), "--epochs", "2", "--workers", "1", *fast]
    r = CliRunner().invoke(train.main, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1] and [x["train_samples"] for x in lines] == [8, 8]
    assert "on-the-fly synthetic" in r.output

    real = make_shards(tmp_path / "kitti", 6, source="kitti", n_futures=1)
    mixed = tmp_path / "mixed"
    args = ["--shards", real, "--mix", "balanced", "-o", mixed, *conf("c8", 8), "--epochs", "1", "--workers",
            "0", *fast]
    r = CliRunner().invoke(train.main, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    assert json.loads((mixed / "metrics.jsonl").read_text())["train_samples"] == 16  # 4 batches of 2 + 2

    r = CliRunner().invoke(train.main, [str(a) for a in ["-o", tmp_path / "bad", *conf("c2", 2), *fast]])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1].startswith("error: --synthetic-per-epoch")
