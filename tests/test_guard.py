"""compare's memorisation guard with a held-out real set (compare.memorisation, `compare --held-out`)."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner
from test_c2st import moving, samples

from synthtraj.cli import cli
from synthtraj.reports import c2st
from synthtraj.reports import compare as cmp
from synthtraj.store.shards import ShardWriter

CFG = cmp.CompareConfig()


def _measured(xy: np.ndarray, drives: int = 4) -> cmp.Measures:
    return cmp.measure_samples(samples(xy, videos=[f"{i % drives:04d}" for i in range(len(xy))]), CFG)


def test_the_held_out_guard_flags_copies_and_passes_an_independent_draw():
    """REAL is the chain's training set: a set that copies its paths (small noise) is closer to them than an
    independent real draw is, flagged; a fresh draw of the same process is not, in every speed bin."""
    train, held = moving(300, 0), moving(300, 1)
    real, other = _measured(train), _measured(held)
    first = np.ones(real.n, bool)  # unused with a held-out set
    copy = train[:200] + np.random.default_rng(2).normal(0, 0.01, (200, 60, 2))
    g = cmp.memorisation(real, _measured(copy), first, CFG, other)
    assert g["design"] == "held-out set" and g["index"] == 300 and g["held_out"]["n"] == 300
    assert g["memorised"] is True and g["synthetic"]["median_moving"] < 0.05 < g["held_out"]["median_moving"]
    assert g["closer_bins"][2] is True
    fresh = moving(300, 7)
    g = cmp.memorisation(real, _measured(fresh), first, CFG, other)
    assert g["memorised"] is False
    s, h = g["synthetic"]["median_moving"], g["held_out"]["median_moving"]
    assert abs(s - h) < 0.25 * h  # the same process: as far from the training paths as held-out real
    assert g["closer_bins"][0] is None and g["closer_bins"][2] is False  # no standing paths in either set
    # without a held-out set: the halves design, named conservative in the printed line
    g = cmp.memorisation(real, _measured(fresh), cmp.halves(real, 0)[0], CFG)
    assert g["design"] == "real halves" and g["index"] < 300
    assert "conservative" in cmp.guard_line(g) and "conservative" not in cmp.guard_line(
        cmp.memorisation(real, _measured(fresh), first, CFG, other))


def test_compare_cli_takes_a_held_out_set(tmp_path, monkeypatch):
    from sklearn.linear_model import LogisticRegression

    monkeypatch.setattr(c2st, "classifier", lambda family, seed: LogisticRegression())  # fast; layout counts
    real, held, syn = moving(120, 0), moving(80, 1), moving(120, 2)
    for name, xy in (("real", real), ("held", held), ("syn", syn)):
        (tmp_path / name).mkdir()
        with ShardWriter(tmp_path / name, shard_size=50) as w:
            for s in samples(xy, videos=None if name == "syn" else [f"{i % 3:04d}" for i in range(len(xy))]):
                s.source = "synthetic" if name == "syn" else "kitti"
                w.write(s)
    run = CliRunner().invoke(cli, ["compare", str(tmp_path / "real"), str(tmp_path / "syn"), "--held-out",
                                   str(tmp_path / "held"), "--json", str(tmp_path / "r.json"),
                                   "--workers", "1"])
    assert run.exit_code == 0, run.output
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["held_out"]["samples"] == 80 and rep["memorisation"]["design"] == "held-out set"
    assert rep["memorisation"]["held_out"]["n"] == 80 and "held-out set" in run.output
    bad = CliRunner().invoke(cli, ["compare", str(tmp_path / "real"), str(tmp_path / "syn"), "--held-out",
                                   str(tmp_path / "nope"), "--json", str(tmp_path / "r2.json")])
    assert bad.exit_code == 2 and "nope" in bad.output and not (tmp_path / "r2.json").exists()
