"""Real means real: every converted dataset (kitti, av2, a named table) counts as real in predictor, and a
mixed run combines KITTI and AV2 shards with synthetic ones."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from test_datasets import write_scenario
from test_predictor_data import make_shards

from predictor import train
from predictor.data import BalancedBatchSampler, ShardDataset, is_real
from synthtraj.cli import cli

FAST = ["--width", "8", "--batch-size", "4", "--workers", "0", "--threads", "1"]


def test_is_real():
    assert is_real("kitti") and is_real("av2") and is_real("fleet") and not is_real("synthetic")


def test_mixed_run_with_kitti_and_av2(tmp_path):
    pytest.importorskip("pyarrow", reason="AV2 scenarios are Parquet: pip install 'synthtraj[parquet]'")
    write_scenario(tmp_path / "scen", "aaa")
    res = CliRunner().invoke(cli, ["convert", str(tmp_path / "scen"), "-o", str(tmp_path / "av2")])
    assert res.exit_code == 0, res.output
    kitti = make_shards(tmp_path / "kitti", 6, "kitti", n_futures=1)
    syn = make_shards(tmp_path / "syn", 12)
    ds = ShardDataset([kitti, tmp_path / "av2", syn], limit=6)
    assert ds.sources == ["kitti", "av2", "synthetic"] and ds.real.tolist() == [True] * 12 + [False] * 6
    batches = list(BalancedBatchSampler(ds.real, 4))
    assert all(sum(ds.real[i] for i in b) == 2 for b in batches)
    assert {i for b in batches for i in b if ds.real[i]} == set(range(12))  # both real sets are drawn
    out, conf = tmp_path / "run", tmp_path / "c.toml"
    conf.write_text('[train]\nlimit = 6\nprecision = "fp32"\n')
    r = CliRunner().invoke(
        train.main,
        [
            str(a)
            for a in [
                "--shards",
                kitti,
                "--shards",
                tmp_path / "av2",
                "--shards",
                syn,
                "--mix",
                "balanced",
                "--config",
                conf,
                "--eval-shards",
                kitti,
                "--epochs",
                "1",
                "--max-steps",
                "3",
                "-o",
                out,
                *FAST,
            ]
        ],
    )
    assert r.exit_code == 0, r.output
    assert "train 18 samples (12 real)" in r.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 3 and np.isfinite(lines[-1]["train_loss"])
