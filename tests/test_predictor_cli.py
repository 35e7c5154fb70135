"""predictor.train / predictor.evaluate end to end on tiny shards, resume, and every bad input -> exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_predictor_data import make_shards, toy_sample

from predictor import evaluate, train
from predictor.checkpoint import save_checkpoint
from predictor.data import BalancedBatchSampler, ShardDataset, trajectories
from predictor.model import ModelConfig, Predictor, fit_anchors, fit_linear_prior, fit_mlp_prior
from synthtraj.shards import ShardWriter

FAST = ["--width", "8", "--batch-size", "4", "--workers", "0", "--precision", "fp32", "--threads", "1"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("shards")
    return {"syn": make_shards(root / "syn", 12), "real": make_shards(root / "real", 10, "kitti", n_futures=1),
            "test": make_shards(root / "test", 9, "kitti", seed=5, n_futures=1)}


def run(main, args: list[str]):
    return CliRunner().invoke(main, [str(a) for a in args])


def train_args(shards, out, *extra) -> list:
    return ["--shards", shards["syn"], "--eval-shards", shards["test"], "-o", out, *FAST, *extra]


def test_train_then_evaluate(shards, tmp_path):
    out = tmp_path / "run"
    r = run(train.main, train_args(shards, out, "--epochs", "2", "--limit", "8", "--val-shards", shards["real"]))
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1] and lines[1]["step"] == 4  # 8 samples / batch 4, 2 epochs
    assert {"train_loss", "eval_fde_4s", "eval_ade_1s", "val_fde_4s", "samples_per_s"} <= set(lines[0])
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert {"model", "optimizer", "config", "epoch", "best_metric"} <= set(ckpt) and ckpt["epoch"] == 1
    assert ckpt["config"]["width"] == 8
    # the MLP prior (recipe 6) was fitted on the training samples (the first 8 of syn) and travels in the
    # checkpoint; no anchors
    ds = ShardDataset([shards["syn"]], limit=8)
    past = np.stack([ds.sample(i).past for i in range(8)]).astype(np.float32)
    fut = np.stack([ds.sample(i).futures[0] for i in range(8)]).astype(np.float32)
    cfg = ModelConfig.from_dict(ckpt["config"])
    assert cfg.prior == "mlp" and not cfg.anchors
    want = Predictor(cfg)
    fit_mlp_prior(want, past, fut, seed=0)
    for name, value in want.mlp.state_dict().items():
        torch.testing.assert_close(ckpt["model"][f"mlp.{name}"], value)
    best = torch.load(out / "best.pt", weights_only=True)  # chosen on validation, not on the test shards
    assert best["metric"] == "val_fde_4s" and best["best_metric"] == min(x["val_fde_4s"] for x in lines)
    assert best["epoch"] == min(lines, key=lambda x: x["val_fde_4s"])["epoch"]

    js, md, png = tmp_path / "m.json", tmp_path / "m.md", tmp_path / "png"
    r = run(evaluate.main, ["--checkpoint", out / "best.pt", "--shards", shards["test"], "--json", js,
                            "--markdown", md, "--png", png, "--png-count", "2", "--precision", "fp32"])
    assert r.exit_code == 0, r.output
    assert "protocol mantra" in r.output and "FDE 4s" in r.output
    m = json.loads(js.read_text())
    assert m["n"] == 9 and m["k"] == 5 and m["protocol"] == ["mantra"]
    assert m["fde_4s"] == pytest.approx(lines[best["epoch"]]["eval_fde_4s"], rel=1e-4)  # as training's eval
    assert "| method |" in md.read_text()
    assert len(list(png.glob("sample_*.png"))) == 2


def test_anchor_source_real_fits_on_the_real_samples_only(shards, tmp_path):
    """--anchor-source real: a mixed run's anchors are those of its real samples alone; a run without real
    samples falls back to all of them (the default's anchors)."""
    def anchors(out, *extra):
        r = run(train.main, ["--shards", shards["syn"], *extra, "-o", out, *FAST, "--epochs", "1", "--max-steps", "1",
                             "--prior", "velocity"])  # recipe 5's head: the anchors
        assert r.exit_code == 0, r.output
        return torch.load(out / "last.pt", weights_only=True)["model"]["anchors"].numpy()

    past, fut = trajectories(ShardDataset([shards["real"]]))  # every real sample
    mixed = ["--shards", shards["real"], "--mix", "balanced"]
    got = anchors(tmp_path / "real", *mixed, "--anchor-source", "real")
    np.testing.assert_allclose(got, fit_anchors(past, fut, ModelConfig(width=8), mirror=True), rtol=1e-5)
    assert not np.allclose(got, anchors(tmp_path / "all", *mixed))  # the default also fits the synthetic ones
    assert np.array_equal(anchors(tmp_path / "syn-real", "--anchor-source", "real"), anchors(tmp_path / "syn-all"))


def test_prior_futures_every_fits_the_mlp_on_every_future(shards, tmp_path):
    """--prior-futures every: the MLP prior is fitted on one row per future (a sample's past repeated), so a
    multi-future set gives another prior than the first futures do, and a single-future (real) set the same."""
    def mlp(out, data, *extra):
        r = run(train.main, ["--shards", data, "-o", out, *FAST, "--epochs", "1", "--max-steps", "1", *extra])
        assert r.exit_code == 0, r.output
        return torch.load(out / "last.pt", weights_only=True)["model"]

    ds = ShardDataset([shards["syn"]])
    past, fut = trajectories(ds, every_future=True)
    assert len(past) == sum(len(ds.sample(i).futures) for i in range(len(ds))) > len(ds)
    want = Predictor(ModelConfig(width=8, prior="mlp", anchors=False))
    fit_mlp_prior(want, past, fut, seed=0)
    got = mlp(tmp_path / "every", shards["syn"], "--prior-futures", "every")
    first = mlp(tmp_path / "first", shards["syn"])
    for name, value in want.mlp.state_dict().items():
        torch.testing.assert_close(got[f"mlp.{name}"], value)
    assert not torch.allclose(got["mlp.net.0.weight"], first["mlp.net.0.weight"])
    real_every, real_first = mlp(tmp_path / "re", shards["real"], "--prior-futures", "every"), mlp(tmp_path / "rf", shards["real"])
    assert all(torch.equal(real_every[k], real_first[k]) for k in real_first)  # one future each: the same run
    r = run(train.main, ["--shards", shards["syn"], "-o", tmp_path / "bad", *FAST, "--prior-futures", "all"])
    assert r.exit_code == 2 and "--prior-futures" in r.output


def test_linear_prior_is_fitted_when_training_starts_and_kept_in_the_checkpoint(shards, tmp_path):
    """--prior linear: the checkpoint holds the least-squares map of the training samples (and their mirror
    images), the anchors are fitted around it, and evaluate's predictions from that checkpoint use it."""
    out = tmp_path / "lp"
    r = run(train.main, ["--shards", shards["syn"], "-o", out, *FAST, "--epochs", "1", "--max-steps", "1",
                         "--prior", "linear"])
    assert r.exit_code == 0, r.output
    state = torch.load(out / "last.pt", weights_only=True)
    past, fut = trajectories(ShardDataset([shards["syn"]]))
    want = fit_linear_prior(past, fut, mirror=True)
    np.testing.assert_allclose(state["model"]["linear"].numpy(), want, rtol=1e-4, atol=1e-4)
    cfg = ModelConfig(width=8, prior="linear")
    np.testing.assert_allclose(state["model"]["anchors"].numpy(),
                               fit_anchors(past, fut, cfg, mirror=True, linear=want), rtol=1e-4, atol=1e-4)
    assert state["config"]["prior"] == "linear"
    r = run(evaluate.main, ["--checkpoint", out / "last.pt", "--shards", shards["test"], "--precision", "fp32"])
    assert r.exit_code == 0, r.output
    off = tmp_path / "off"
    assert run(train.main, ["--shards", shards["syn"], "-o", off, *FAST, "--epochs", "1", "--max-steps", "1"]).exit_code == 0
    assert "linear" not in torch.load(off / "last.pt", weights_only=True)["model"]  # the default: no such buffer
    mlp = tmp_path / "mlp"  # --prior mlp: the fitted MLP in the checkpoint, no anchors
    r = run(train.main, ["--shards", shards["syn"], "-o", mlp, *FAST, "--epochs", "1", "--max-steps", "1",
                         "--prior", "mlp"])
    assert r.exit_code == 0, r.output
    state = torch.load(mlp / "last.pt", weights_only=True)
    assert state["config"]["prior"] == "mlp" and state["config"]["anchors"] is False
    assert any(k.startswith("mlp.") for k in state["model"])
    r = run(evaluate.main, ["--checkpoint", mlp / "last.pt", "--shards", shards["test"], "--precision", "fp32"])
    assert r.exit_code == 0, r.output


def test_without_val_shards_there_is_no_best(shards, tmp_path):
    out = tmp_path / "run"
    r = run(train.main, train_args(shards, out, "--epochs", "2", "--limit", "8"))  # test shards: report only
    assert r.exit_code == 0, r.output
    assert (out / "last.pt").exists() and not (out / "best.pt").exists()
    assert torch.load(out / "last.pt", weights_only=True)["metric"] is None


@pytest.mark.parametrize("crash_at, map_dropout", [(2, 0.0), (4, 0.0), (2, 0.5)])
def test_mid_epoch_resume_equals_an_uninterrupted_run(shards, tmp_path, monkeypatch, crash_at, map_dropout):
    """Killed right after a mid-epoch checkpoint (epoch 0 at step 4, or epoch 1 at step 8), a resumed run
    ends with the weights of one never stopped: the same batches, mirror flips, blanked maps, dropout and
    learning rates."""
    def cfg(name: str, resume: bool = False) -> train.TrainConfig:
        # 12 synthetic + 10 real, balanced batches of 4: 6 steps an epoch; last.pt at steps 2, 4, 6 (epoch end)
        return train.TrainConfig(shards=[str(shards["syn"]), str(shards["real"])], mix="balanced", epochs=2,
                                 batch_size=4, workers=0, precision="fp32", threads=1, checkpoint_every=2,
                                 map_dropout=map_dropout, out=str(tmp_path / name), resume=resume)

    model_cfg = ModelConfig(width=8)
    train.train(cfg("whole"), model_cfg, log=lambda s: None)
    saved = []

    def save_then_crash(state, path):
        save_checkpoint(state, path)
        saved.append((state["step"], state["batch"]))
        if len(saved) == crash_at:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "save_checkpoint", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        train.train(cfg("cut"), model_cfg, log=lambda s: None)
    monkeypatch.undo()
    assert saved[-1] == ((4, 4) if crash_at == 2 else (8, 2))  # (step, batches done in its epoch)
    train.train(cfg("cut", resume=True), model_cfg, log=lambda s: None)
    whole = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)
    cut = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    assert cut["step"] == whole["step"] == 12
    assert all(torch.equal(whole["model"][k], cut["model"][k]) for k in whole["model"])
    lines = [json.loads(s) for s in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1] and lines[-1]["train_samples"] == 24  # the whole epoch


def test_baselines(shards, tmp_path):
    r = run(evaluate.main, ["--baseline", "cv", "--shards", shards["test"], "--json", tmp_path / "cv.json"])
    assert r.exit_code == 0, r.output
    cv = json.loads((tmp_path / "cv.json").read_text())
    assert cv["fde_4s"] == pytest.approx(0.0, abs=1e-4)  # the toy test futures keep their speed exactly
    r = run(evaluate.main, ["--baseline", "linear", "--train-shards", shards["real"], "--shards", shards["test"]])
    assert r.exit_code == 0, r.output
    assert "linear" in r.output
    r = run(evaluate.main, ["--baseline", "linear", "--shards", shards["test"]])
    assert r.exit_code == 2 and "--train-shards" in r.output


def test_evaluate_by_tag(tmp_path):
    """--by-tag: one row per tag value, each the metrics of its samples alone (here MANTRA-like zeroed windows,
    where constant velocity misses by the whole 4 s of motion, and moving ones, where it is exact)."""
    rng = np.random.default_rng(3)
    (tmp_path / "t").mkdir()
    with ShardWriter(tmp_path / "t", shard_size=4, metadata={"protocol": "mantra"}) as w:
        for i in range(9):
            s = toy_sample(i, rng, "kitti", 1)
            if i % 3 == 0:
                s.futures[:] = 0  # moving past, zero future: CV's 4 s error is 40 steps of its speed
            w.write(replace(s, tags={"protocol": "mantra", **({"zeroed": "true"} if i % 3 == 0 else {})}))
    r = run(evaluate.main, ["--baseline", "cv", "--shards", tmp_path / "t", "--by-tag", "zeroed",
                            "--json", tmp_path / "m.json"])
    assert r.exit_code == 0, r.output
    assert "zeroed=true (3)" in r.output and "zeroed=- (6)" in r.output
    m = json.loads((tmp_path / "m.json").read_text())
    by = m["by_tag"]["zeroed"]
    assert by["true"]["n"] == 3 and by["-"]["n"] == 6 and by["-"]["fde_4s"] == pytest.approx(0, abs=1e-4)
    assert by["true"]["fde_4s"] > 10  # >= 0.3 m a step, 40 steps
    assert m["fde_4s"] == pytest.approx(by["true"]["fde_4s"] * 3 / 9, rel=1e-6)


def test_resume_continues_and_checks_the_config(shards, tmp_path):
    out = tmp_path / "run"
    assert run(train.main, train_args(shards, out, "--epochs", "1", "--limit", "8")).exit_code == 0
    r = run(train.main, train_args(shards, out, "--epochs", "1", "--limit", "8"))
    assert r.exit_code == 2 and "--resume" in r.output  # never overwrites a run silently
    r = run(train.main, train_args(shards, out, "--epochs", "2", "--limit", "8", "--resume"))
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1] and lines[-1]["step"] == 4
    args = train_args(shards, out, "--epochs", "3", "--resume")
    args[args.index("--width") + 1] = "16"
    r = run(train.main, args)
    assert r.exit_code == 2 and "another model config" in r.output and "width" in r.output


def test_same_seed_same_weights_and_balanced_mix(shards, tmp_path):
    args = ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST, "--epochs", "1",
            "--max-steps", "2"]
    for name in ("a", "b"):
        r = run(train.main, [*args, "-o", tmp_path / name])
        assert r.exit_code == 0, r.output
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    r = run(train.main, ["--shards", shards["syn"], "--mix", "balanced", *FAST, "-o", tmp_path / "c"])
    assert r.exit_code == 2 and "both real" in r.output


def test_init_fine_tunes_from_a_checkpoint(shards, tmp_path):
    """--init starts a fresh run (step 0, new optimiser) from another run's weights and anchors: with a learning
    rate too small to move them, the fine-tuned weights are the pre-trained ones; another width is refused."""
    pre = tmp_path / "pre"
    assert run(train.main, ["--shards", shards["syn"], "-o", pre, *FAST, "--max-steps", "2"]).exit_code == 0
    ft_args = ["--shards", shards["real"], *FAST, "--max-steps", "1", "--lr", "1e-12", "--init", pre / "last.pt"]
    r = run(train.main, [*ft_args, "-o", tmp_path / "ft"])
    assert r.exit_code == 0, r.output
    a = torch.load(pre / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)
    assert b["step"] == 1 and b["train_config"]["init"] == str(pre / "last.pt")
    assert all(torch.allclose(a["model"][k].float(), b["model"][k].float(), atol=1e-6) for k in a["model"])
    assert torch.equal(a["model"]["anchors"], b["model"]["anchors"])  # not refitted on the real futures
    r = run(train.main, ["--shards", shards["real"], *FAST, "--max-steps", "1", "-o", tmp_path / "fresh"])
    fresh = torch.load(tmp_path / "fresh" / "last.pt", weights_only=True)["model"]
    assert not all(torch.allclose(a["model"][k].float(), fresh[k].float(), atol=1e-6) for k in fresh)
    args = [*ft_args, "-o", tmp_path / "wide"]
    args[args.index("--width") + 1] = "16"
    r = run(train.main, args)
    assert r.exit_code == 2 and "--init" in r.output and "width" in r.output
    assert not (tmp_path / "wide" / "last.pt").exists()


def test_real_share_reaches_the_sampler(shards, tmp_path, monkeypatch):
    shares = []
    monkeypatch.setattr(train, "BalancedBatchSampler", lambda *a: shares.append(a[-1]) or BalancedBatchSampler(*a))
    r = run(train.main, ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST,
                         "--max-steps", "1", "--real-share", "0.75", "-o", tmp_path / "rs"])
    assert r.exit_code == 0, r.output
    assert shares == [0.75]
    assert torch.load(tmp_path / "rs" / "last.pt", weights_only=True)["train_config"]["real_share"] == 0.75
    for bad in ("1", "0", "nan"):
        r = run(train.main, ["--shards", shards["syn"], *FAST, "--real-share", bad, "-o", tmp_path / "bad"])
        assert r.exit_code == 2 and "--real-share" in r.output


def test_real_share_end_ramps_the_sampler_over_the_run(shards, tmp_path, monkeypatch):
    ramps = []
    real_ramp = BalancedBatchSampler.ramp_to
    monkeypatch.setattr(BalancedBatchSampler, "ramp_to", lambda self, *a: ramps.append(a) or real_ramp(self, *a))
    r = run(train.main, ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST,
                         "--max-steps", "2", "--real-share-end", "1", "-o", tmp_path / "ramp"])
    assert r.exit_code == 0, r.output
    assert ramps == [(1.0, 2)]  # to all real at the run's last step (--max-steps)
    assert torch.load(tmp_path / "ramp" / "last.pt", weights_only=True)["train_config"]["real_share_end"] == 1.0
    for args, bad in [(["--mix", "balanced", "--shards", shards["real"]], "0"), ([], "1")]:
        r = run(train.main, ["--shards", shards["syn"], *args, *FAST, "--real-share-end", bad, "-o", tmp_path / "bad"])
        assert r.exit_code == 2 and "--real-share-end" in r.output, r.output
        assert not (tmp_path / "bad" / "last.pt").exists()


def test_map_dropout_blanks_the_share_of_maps_it_names(shards, tmp_path, monkeypatch):
    """--map-dropout P: each training sample's three crops become all background (label 0) with probability P,
    drawn from the seed; 0 leaves every map as it is, 1 gives a past-only network."""
    from predictor.model import Predictor

    seen = []
    real_forward = Predictor.forward
    monkeypatch.setattr(Predictor, "forward", lambda self, past, crops: seen.append(crops.flatten(1).amax(1))
                        or real_forward(self, past, crops))

    def blank_share(p: str, out: str) -> float:
        seen.clear()
        r = run(train.main, ["--shards", shards["syn"], *FAST, "--epochs", "3", "--map-dropout", p, "-o", tmp_path / out])
        assert r.exit_code == 0, r.output
        assert len(seen) == 9  # 12 samples / batch 4, 3 epochs; nothing evaluated
        return float((torch.cat(seen) == 0).float().mean())

    assert blank_share("0", "p0") == 0  # every toy map has road in its crops
    assert blank_share("1", "p1") == 1
    half = blank_share("0.5", "p05")
    assert 0.2 < half < 0.8  # 36 draws
    assert blank_share("0.5", "p05b") == half  # the same seed blanks the same samples
    assert torch.load(tmp_path / "p05" / "last.pt", weights_only=True)["train_config"]["map_dropout"] == 0.5
    for bad in ("1.5", "-0.1", "nan"):
        r = run(train.main, train_args(shards, tmp_path / "bad", "--map-dropout", bad))
        assert r.exit_code == 2 and "--map-dropout" in r.output, r.output
        assert not (tmp_path / "bad" / "last.pt").exists()


def test_cost_dropout_clip_and_balance_flags_reach_the_run(shards, tmp_path):
    """--cost distance trains on the distance (a loss in metres: the same run's squared loss is larger on these
    far-off toy samples), --dropout sets the decoder's, --grad-clip 0 trains unclipped, --syn-speed-balance
    weighs a balanced mix's synthetic draws; all are recorded; bad values exit 2."""
    losses = {}
    for cost, clip in (("squared", "1"), ("distance", "0")):
        r = run(train.main, ["--shards", shards["syn"], *FAST, "--epochs", "1", "--cost", cost, "--dropout", "0",
                             "--grad-clip", clip, "-o", tmp_path / cost])
        assert r.exit_code == 0, r.output
        losses[cost] = json.loads((tmp_path / cost / "metrics.jsonl").read_text().splitlines()[0])["train_loss"]
        ckpt = torch.load(tmp_path / cost / "last.pt", weights_only=True)
        assert ckpt["train_config"]["cost"] == cost and ckpt["config"]["dropout"] == 0.0
        assert ckpt["train_config"]["grad_clip"] == float(clip)
    assert 0 < losses["distance"] < losses["squared"]
    mixed = ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST, "--epochs", "1"]
    r = run(train.main, [*mixed, "--syn-speed-balance", "1", "-o", tmp_path / "balanced"])
    assert r.exit_code == 0, r.output
    assert torch.load(tmp_path / "balanced" / "last.pt", weights_only=True)["train_config"]["syn_speed_balance"] == 1
    for flag, bad in [("--cost", "huber"), ("--dropout", "1.5"), ("--dropout", "nan"), ("--grad-clip", "-1"),
                      ("--grad-clip", "inf"), ("--syn-speed-balance", "1.5"), ("--syn-speed-balance", "0.5")]:
        r = run(train.main, train_args(shards, tmp_path / "bad", flag, bad))  # 0.5 without --mix balanced
        assert r.exit_code == 2 and flag in r.output, r.output
        assert not (tmp_path / "bad" / "last.pt").exists()


def corrupt_checkpoint(path: Path, tmp_path: Path) -> Path:
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["width"] = 16
    bad = tmp_path / "other-config.pt"
    torch.save(ckpt, bad)
    return bad


def test_bad_input_is_one_line_exit_2(shards, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    manifest_dir = make_shards(tmp_path / "v2", 3)
    m = json.loads((manifest_dir / "manifest.json").read_text())
    m["schema_version"] = 99
    (manifest_dir / "manifest.json").write_text(json.dumps(m))
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    ok_run = tmp_path / "ok"
    assert run(train.main, train_args(shards, ok_run, "--epochs", "1", "--max-steps", "1")).exit_code == 0
    other = corrupt_checkpoint(ok_run / "last.pt", tmp_path)
    cases = [
        (train.main, ["--shards", tmp_path / "missing", "-o", tmp_path / "x"], "missing"),
        (train.main, ["--shards", empty, "-o", tmp_path / "x"], "manifest.json"),
        (train.main, ["--shards", manifest_dir, "-o", tmp_path / "x"], "schema version"),
        (train.main, ["--shards", shards["syn"], "--epochs", "0", "-o", tmp_path / "x"], "--epochs"),
        (train.main, ["--shards", shards["syn"], "--loss", "huber", "-o", tmp_path / "x"], "--loss"),
        (train.main, ["--shards", shards["syn"], "--anchor-source", "synthetic", "-o", tmp_path / "x"],
         "--anchor-source"),
        (train.main, ["-o", tmp_path / "x"], "--shards"),
        (train.main, ["--shards", shards["syn"], "--eval-shards", empty, "-o", tmp_path / "x"], "manifest"),
        (evaluate.main, ["--checkpoint", garbage, "--shards", shards["test"]], "garbage.pt"),
        (evaluate.main, ["--checkpoint", other, "--shards", shards["test"]], "model config"),
        (evaluate.main, ["--checkpoint", tmp_path / "none.pt", "--shards", shards["test"]], "none.pt"),
        (evaluate.main, ["--shards", shards["test"]], "--checkpoint"),
        (evaluate.main, ["--baseline", "cv", "--shards", empty], "manifest.json"),
    ]
    for main, args, needle in cases:
        r = run(main, args)
        assert r.exit_code == 2, (args, r.output)
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], (args, r.output)
    assert not (tmp_path / "x" / "last.pt").exists()


@pytest.mark.slow
def test_two_processes_end_with_identical_weights(shards, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
           "predictor.train", "--shards", str(shards["syn"]), "-o", str(out), *FAST, "--epochs", "3",
           "--dump-rank-weights"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=180, env=env)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    w0 = torch.load(out / "rank0.pt", weights_only=True)
    w1 = torch.load(out / "rank1.pt", weights_only=True)
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    torch.manual_seed(0)
    init = train.Predictor(train.ModelConfig(width=8)).state_dict()
    assert any(not torch.equal(w0[k], init[k]) for k in w0)  # the 3 steps changed the weights
    recs = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]  # written by rank 0 only
    # 12 samples, 2 ranks x batch 4 (drop_last): one step per epoch, 8 samples seen
    assert [r["step"] for r in recs] == [1, 2, 3] and recs[0]["train_samples"] == 8


def test_train_flag_defaults_are_the_config_defaults():
    """`python -m predictor.train` and TrainConfig train the same recipe: every flag with a default has the
    config field's (the per-sample loss weight of recipe 5 included)."""
    from dataclasses import fields

    from predictor.train import TrainConfig, main

    config = {f.name: f.default for f in fields(TrainConfig)}
    flags = {p.name: p.default for p in main.params if p.name in config}
    set_ = {k: v for k, v in flags.items() if v is not None and type(v).__name__ != "Sentinel"}  # click's UNSET
    assert "weighting" in set_ and set_["weighting"] == config["weighting"] == "sample"
    assert {k: config[k] for k in set_} == set_
