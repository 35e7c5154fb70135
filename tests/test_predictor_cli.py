"""predictor.train / predictor.evaluate end to end on tiny shards, resume, and every bad input -> exit 2."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import fields as dataclass_fields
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
from synthtraj.settings import to_toml
from synthtraj.store.shards import ShardWriter

_TMP = Path(tempfile.mkdtemp(prefix="predictor-cli-"))
(_TMP / "fp32.toml").write_text('[train]\nprecision = "fp32"\n')
FAST = ["--width", "8", "--batch-size", "4", "--workers", "0", "--config", _TMP / "fp32.toml", "--threads",
        "1"]
_COUNT = itertools.count()


def conf(**settings) -> list:
    """["--config", FILE] setting TrainConfig and ModelConfig fields (each into its table), for the settings
    that have no flag."""
    model = {f.name for f in dataclass_fields(ModelConfig)}
    path = _TMP / f"c{next(_COUNT)}.toml"
    path.write_text(to_toml({"train": {k: v for k, v in settings.items() if k not in model},
                             "model": {k: v for k, v in settings.items() if k in model}}))
    return ["--config", path]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("shards")
    return {"syn": make_shards(root / "syn", 12),
            "real": make_shards(root / "real", 10, "kitti", n_futures=1),
            "test": make_shards(root / "test", 9, "kitti", seed=5, n_futures=1)}


def run(main, args: list[str]):
    return CliRunner().invoke(main, [str(a) for a in args])


def train_args(shards, out, *extra) -> list:
    return ["--shards", shards["syn"], "--eval-shards", shards["test"], "-o", out, *FAST, *extra]


def test_train_then_evaluate(shards, tmp_path):
    out = tmp_path / "run"
    r = run(train.main,
            train_args(shards, out, "--epochs", "2", *conf(limit=8), "--val-shards", shards["real"]))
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


def test_linear_prior_is_fitted_when_training_starts_and_kept_in_the_checkpoint(shards, tmp_path):
    """--prior linear: the checkpoint holds the least-squares map of the training samples (and their mirror
    images), the anchors are fitted around it, and evaluate's predictions from that checkpoint use it."""
    out = tmp_path / "lp"
    r = run(train.main, ["--shards", shards["syn"], "-o", out, *FAST, "--epochs", "1", "--max-steps", "1",
                         *conf(prior="linear", anchors=True)])
    assert r.exit_code == 0, r.output
    state = torch.load(out / "last.pt", weights_only=True)
    past, fut = trajectories(ShardDataset([shards["syn"]]))
    want = fit_linear_prior(past, fut, mirror=True)
    np.testing.assert_allclose(state["model"]["linear"].numpy(), want, rtol=1e-4, atol=1e-4)
    cfg = ModelConfig(width=8, prior="linear")
    np.testing.assert_allclose(state["model"]["anchors"].numpy(),
                               fit_anchors(past, fut, cfg, mirror=True, linear=want), rtol=1e-4, atol=1e-4)
    assert state["config"]["prior"] == "linear"
    r = run(evaluate.main,
            ["--checkpoint", out / "last.pt", "--shards", shards["test"], "--precision", "fp32"])
    assert r.exit_code == 0, r.output
    off = tmp_path / "off"
    assert run(train.main, ["--shards", shards["syn"], "-o", off, *FAST, "--epochs", "1", "--max-steps",
                            "1"]).exit_code == 0
    # the default: no such buffer
    assert "linear" not in torch.load(off / "last.pt", weights_only=True)["model"]
    mlp = tmp_path / "mlp"  # prior mlp (the default): the fitted MLP in the checkpoint, no anchors
    r = run(train.main, ["--shards", shards["syn"], "-o", mlp, *FAST, "--epochs", "1", "--max-steps", "1"])
    assert r.exit_code == 0, r.output
    state = torch.load(mlp / "last.pt", weights_only=True)
    assert state["config"]["prior"] == "mlp" and state["config"]["anchors"] is False
    assert any(k.startswith("mlp.") for k in state["model"])
    r = run(evaluate.main,
            ["--checkpoint", mlp / "last.pt", "--shards", shards["test"], "--precision", "fp32"])
    assert r.exit_code == 0, r.output


def test_without_val_shards_there_is_no_best(shards, tmp_path):
    out = tmp_path / "run"
    r = run(train.main, train_args(shards, out, "--epochs", "2", *conf(limit=8)))  # test shards: report only
    assert r.exit_code == 0, r.output
    assert (out / "last.pt").exists() and not (out / "best.pt").exists()
    assert torch.load(out / "last.pt", weights_only=True)["metric"] is None


@pytest.mark.parametrize("crash_at", [2, 4])
def test_mid_epoch_resume_equals_an_uninterrupted_run(shards, tmp_path, monkeypatch, crash_at):
    """Killed right after a mid-epoch checkpoint (epoch 0 at step 4, or epoch 1 at step 8), a resumed run
    ends with the weights of one never stopped: the same batches, mirror flips, dropout and learning rates."""
    def cfg(name: str, resume: bool = False) -> train.TrainConfig:
        # 12 synthetic + 10 real, balanced batches of 4: 6 steps an epoch; last.pt at steps 2, 4, 6 (epoch
        # end)
        return train.TrainConfig(shards=[str(shards["syn"]), str(shards["real"])], mix="balanced", epochs=2,
                                 batch_size=4, workers=0, precision="fp32", threads=1, checkpoint_every=2,
                                 out=str(tmp_path / name), resume=resume)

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
    r = run(evaluate.main,
            ["--baseline", "linear", "--train-shards", shards["real"], "--shards", shards["test"]])
    assert r.exit_code == 0, r.output
    assert "linear" in r.output
    r = run(evaluate.main, ["--baseline", "linear", "--shards", shards["test"]])
    assert r.exit_code == 2 and "--train-shards" in r.output


def test_evaluate_by_tag(tmp_path):
    """--by-tag: one row per tag value, each the metrics of its samples alone (here MANTRA-like zeroed
    windows, where constant velocity misses by the whole 4 s of motion, and moving ones, where it is
    exact)."""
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
    assert run(train.main, train_args(shards, out, "--epochs", "1", *conf(limit=8))).exit_code == 0
    r = run(train.main, train_args(shards, out, "--epochs", "1", *conf(limit=8)))
    assert r.exit_code == 2 and "--resume" in r.output  # never overwrites a run silently
    r = run(train.main, train_args(shards, out, "--epochs", "2", *conf(limit=8), "--resume"))
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1] and lines[-1]["step"] == 4
    args = train_args(shards, out, "--epochs", "3", "--resume")
    args[args.index("--width") + 1] = "16"
    r = run(train.main, args)
    assert r.exit_code == 2 and "another model config" in r.output and "width" in r.output


def test_same_seed_same_weights_and_balanced_mix(shards, tmp_path):
    args = ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST, "--epochs",
            "1", "--max-steps", "2"]
    for name in ("a", "b"):
        r = run(train.main, [*args, "-o", tmp_path / name])
        assert r.exit_code == 0, r.output
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    r = run(train.main, ["--shards", shards["syn"], "--mix", "balanced", *FAST, "-o", tmp_path / "c"])
    assert r.exit_code == 2 and "both real" in r.output


def test_init_fine_tunes_from_a_checkpoint(shards, tmp_path):
    """--init starts a fresh run (step 0, new optimiser) from another run's weights and anchors: with a
    learning rate too small to move them, the fine-tuned weights are the pre-trained ones; another width is
    refused."""
    pre = tmp_path / "pre"
    assert run(train.main, ["--shards", shards["syn"], "-o", pre, *FAST, "--max-steps", "2"]).exit_code == 0
    ft_args = ["--shards", shards["real"], *FAST, "--max-steps", "1", "--lr", "1e-12", "--init",
               pre / "last.pt"]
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
    monkeypatch.setattr(train, "BalancedBatchSampler",
                        lambda *a: shares.append(a[-1]) or BalancedBatchSampler(*a))
    r = run(train.main, ["--shards", shards["syn"], "--shards", shards["real"], "--mix", "balanced", *FAST,
                         "--max-steps", "1", *conf(real_share=0.75), "-o", tmp_path / "rs"])
    assert r.exit_code == 0, r.output
    assert shares == [0.75]
    assert torch.load(tmp_path / "rs" / "last.pt", weights_only=True)["train_config"]["real_share"] == 0.75
    for bad in (1, 0, float("nan")):
        r = run(train.main, ["--shards", shards["syn"], *FAST, *conf(real_share=bad), "-o", tmp_path / "bad"])
        assert r.exit_code == 2 and "real_share" in r.output


def test_dropout_and_clip_settings_reach_the_run(shards, tmp_path):
    """dropout (the decoder's) and grad_clip (0: unclipped) set in --config reach the run and are recorded;
    bad values exit 2 naming the setting."""
    r = run(train.main, ["--shards", shards["syn"], *FAST, "--epochs", "1", *conf(dropout=0.0, grad_clip=0.0),
                         "-o", tmp_path / "run"])
    assert r.exit_code == 0, r.output
    ckpt = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert ckpt["config"]["dropout"] == 0.0 and ckpt["train_config"]["grad_clip"] == 0.0
    for name, bad in [("dropout", 1.5), ("dropout", float("nan")), ("grad_clip", -1.0),
                      ("grad_clip", float("inf"))]:
        r = run(train.main, train_args(shards, tmp_path / "bad", *conf(**{name: bad})))
        assert r.exit_code == 2 and name in r.output, r.output
        assert not (tmp_path / "bad" / "last.pt").exists()


def test_print_config_then_config_redoes_the_run(shards, tmp_path):
    """--print-config writes the effective settings (flags, file, preset); --config takes them back: the same
    config, and the run folder's config.toml is that file."""
    args = ["--shards", shards["syn"], *FAST, "--max-steps", "1", "--lr", "0.002", "--preset", "paper"]
    printed = run(train.main, [*args, "-o", tmp_path / "a", "--print-config"])
    assert printed.exit_code == 0, printed.output
    assert 'leftover = "nearest"' in printed.output and "lr = 0.002" in printed.output
    assert 'prior = "velocity"' in printed.output and "velocity_prior = false" in printed.output
    toml = tmp_path / "run.toml"
    toml.write_text(printed.output)
    assert run(train.main, ["--config", toml, "--print-config"]).output == printed.output
    assert run(train.main, ["--config", toml]).exit_code == 0
    assert (tmp_path / "a" / "config.toml").read_text() == printed.output
    ckpt = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    assert ckpt["train_config"]["leftover"] == "nearest" and ckpt["config"]["anchors"] is False


def test_train_talks(shards, tmp_path):
    """Progress from the start (loading, fitting the prior), a bar that counts the steps --max-steps allows,
    JSON lines that are JSON (no Infinity), and a last line naming the checkpoint."""
    r = CliRunner().invoke(train.main, [str(a) for a in ["--shards", shards["syn"], *FAST, "--epochs", "5",
                                                         "--max-steps", "2", "-o", tmp_path / "r"]])
    assert r.exit_code == 0, r.output
    out = r.stdout.strip().splitlines()
    assert out[-1] == f"wrote {tmp_path / 'r' / 'last.pt'}"
    assert json.loads(out[-2])["best_metric"] is None and "Infinity" not in r.stdout
    assert "loading shards" in r.stderr and "fitting the mlp prior" in r.stderr
    assert "2/2" in r.stderr and "/3" not in r.stderr  # 12 samples / 4: 3 batches an epoch, 2 steps allowed


def test_threads_follow_the_cpu_affinity(monkeypatch):
    """Without --threads, torch gets the CPUs this process may run on (taskset, cpusets), not the
    machine's."""
    from predictor import cli

    before = torch.get_num_threads()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    try:
        cli.set_threads(None)
        assert cli.available_cpus() == 1 and torch.get_num_threads() == 1
        cli.set_threads(None, local_world=4)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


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
        (train.main, ["--shards", shards["syn"], *conf(leftover="synthetic"), "-o", tmp_path / "x"],
         "leftover"),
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
           "predictor.train", "--shards", str(shards["syn"]), "-o", str(out), *map(str, FAST), "--epochs",
           "3", *map(str, conf(dump_rank_weights=True))]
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


