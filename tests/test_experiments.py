"""predictor.experiments on tiny shards: every row trained and evaluated, finished runs reused, interrupted
ones resumed, the report over seeds with the paper's numbers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from test_predictor_data import make_shards

from predictor import experiments, train
from predictor.checkpoint import save_checkpoint
from predictor.experiments import Budget

TINY = Budget("tiny", width=8, steps=3, batch_size=4, synthetic=12, workers=0, precision="fp32",
              threads=1, checkpoint_every=1)
RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.fixture()
def tiny_data(tmp_path, monkeypatch) -> dict:
    """Tiny KITTI train / test and synthetic shards in place of the real ones; records the protocols asked."""
    real = make_shards(tmp_path / "real", 10, "kitti", n_futures=1)
    test = make_shards(tmp_path / "test", 9, "kitti", seed=5, n_futures=1)
    syn = make_shards(tmp_path / "syn", 12)
    asked = []

    def kitti_shards(kitti, work, split, protocol="mantra"):
        asked.append((split, protocol))
        return real if split == "train" else test

    monkeypatch.setattr(experiments, "kitti_shards", kitti_shards)
    monkeypatch.setattr(experiments, "synthetic_shards", lambda run, budget, kitti, work, seed: syn)
    return {"asked": asked, "out": tmp_path / "results", "work": tmp_path / "work"}


def test_main_family_runs_resumes_and_reports(tmp_path, tiny_data):
    torch.set_num_threads(1)  # the baselines' fits (run_family leaves threads to the CLI)
    out, work = tiny_data["out"], tiny_data["work"]
    rows = experiments.run_family("main", TINY, tmp_path, work, out, seed=0)
    names = [r["name"] for r in rows]
    assert names == ["constant velocity", "linear", "Kalman", "MLP", "MLP (K=1)", "real", "synthetic",
                     "mixed", "synthetic, then real (fine-tuned)", "paper recipe (real)",
                     "paper recipe (mixed)"]
    saved = json.loads((out / "main-tiny.json").read_text())
    assert [r["name"] for r in saved["rows"]] == names
    for r in saved["rows"]:
        assert r["metrics"]["n"] == 9 and r["protocol"] == "mantra"
        assert r["metrics"]["fde_4s"] >= 0 and r["metrics"]["ade_4s"] >= 0
    trained = [r for r in saved["rows"] if not r.get("baseline")]
    assert all(r["steps"] == 3 and r["train_seconds"] > 0 and r["hardware"]["cores"] for r in trained)
    assert all(len(r["load_avg"]) == 3 for r in trained)
    assert trained[0]["train_samples"] == 10 and trained[2]["train_samples"] == 22  # real; real + synthetic
    paper = trained[-1]["run"]  # the paper's recipe: its head, no velocity prior, no mirror, constant lr
    keys = ("anchors", "leftover", "velocity_prior", "mirror", "schedule")
    assert tuple(paper[k] for k in keys) == (False, "nearest", False, False, "constant")
    # the MLP, trained with seed 0
    assert saved["rows"][3]["seeded"] and saved["rows"][3]["metrics"]["n"] == 9

    # A second call reuses the finished runs (same numbers, no retraining).
    mtime = (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "last.pt").stat().st_mtime
    again = experiments.run_family("main", TINY, tmp_path, work, out, seed=0)
    assert [r["metrics"] for r in again] == [r["metrics"] for r in saved["rows"]]
    assert (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "last.pt").stat().st_mtime == mtime
    # Killed after training but before its result was written: evaluated, not trained again.
    (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "result.json").unlink()
    again = experiments.run_family("main", TINY, tmp_path, work, out, seed=0, only=("mixed",))
    assert again[-1]["metrics"] == saved["rows"][7]["metrics"]
    assert (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "last.pt").stat().st_mtime == mtime
    # Losses' multimodality row is main's mixed run under another name.
    row = experiments.run_family("losses", TINY, tmp_path, work, out, seed=0, only=("multimodality",))[0]
    assert row["name"] == "multimodality" and row["metrics"] == saved["rows"][7]["metrics"]
    # Rows of a family run piecewise (--only) accumulate in its JSON.
    experiments.run_family("losses", TINY, tmp_path, work, out, seed=0, only=("mse",))
    rows = json.loads((out / "losses-tiny.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["mse", "multimodality"]


def test_a_run_killed_mid_epoch_resumes_to_its_budget(tmp_path, tiny_data, monkeypatch):
    out, work = tiny_data["out"], tiny_data["work"]

    def crash(state, path):  # the first mid-epoch checkpoint (step 1 of 2 in epoch 0) is the last write
        save_checkpoint(state, path)
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "save_checkpoint", crash)
    with pytest.raises(KeyboardInterrupt):
        experiments.run_family("main", TINY, tmp_path, work, out, seed=1, only=("real",))
    monkeypatch.setattr(train, "save_checkpoint", save_checkpoint)
    folder = experiments.run_folder(experiments.REAL, TINY, work, 1)
    assert not (folder / "result.json").exists()
    row = experiments.run_family("main", TINY, tmp_path, work, out, seed=1, only=("real",))[-1]
    assert row["steps"] == 3 and row["seed"] == 1 and (folder / "result.json").exists()
    lines = [json.loads(s) for s in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [2, 3]  # epoch 0 finished after the resume, then one step of epoch 1


def test_mixing_family_switches_and_seeds(tmp_path, tiny_data):
    out, work = tiny_data["out"], tiny_data["work"]
    pair = "mixed, pair weight (the paper's; recipe 4 and before)"
    names = ("mixed", pair, "real, clean train", "mixed, 2x steps (real exposure of real)")
    for seed in (0, 1):
        rows = experiments.run_family("mixing", TINY, tmp_path, work, out, seed=seed, only=names)
    by = {r["name"]: r for r in rows}
    assert by["mixed, 2x steps (real exposure of real)"]["steps"] == 6 and by["mixed"]["steps"] == 3
    assert by[pair]["run"]["weighting"] == "pair" and by["mixed"]["run"]["weighting"] == "sample"
    assert ("train", "clean") in tiny_data["asked"]  # the clean train split, and the test split stays mantra
    assert all(p == "mantra" for split, p in tiny_data["asked"] if split == "test")
    text = (out / "README.md").read_text()
    assert "## mixing (tiny budget), over seeds" in text
    assert f"| ours: {pair} | 0, 1 |" in text
    assert "| ours: mixed | 0, 1 |" in text and "| 2.27 / 0.89 |" in text  # the paper's mixed row beside


def test_real_share_and_pretraining_rows(tmp_path, tiny_data):
    """"3/4 real per batch" trains balanced batches of 3 real + 1 synthetic; the fine-tuning row trains main's
    synthetic-only run first (one run folder, shared with main's row) and starts from its last model."""
    out, work = tiny_data["out"], tiny_data["work"]
    rows = experiments.run_family("mixing", TINY, tmp_path, work, out, seed=0,
                                  only=("mixed, 3/4 real per batch",
                                        "synthetic pre-training, real fine-tuning"))
    by = {r["name"]: r for r in rows}
    share = experiments.run_folder(experiments.FAMILIES["mixing"][3], TINY, work, 0) / "last.pt"
    assert torch.load(share, weights_only=True)["train_config"]["real_share"] == 0.75
    ft = by["synthetic pre-training, real fine-tuning"]
    assert ft["steps"] == 3 and ft["train_samples"] == 10  # the real split only, after the synthetic run
    assert ft["pretrain"]["steps"] == 3 and ft["pretrain"]["train_seconds"] > 0
    assert "3 synthetic + 3 real steps × 4" in (out / "README.md").read_text()
    synthetic = next(r for r in experiments.FAMILIES["main"] if r.name == "synthetic")
    pre = experiments.run_folder(synthetic, TINY, work, 0)
    assert (pre / "result.json").exists()  # main's synthetic row is now a finished run
    ft_ckpt = torch.load(experiments.run_folder(experiments.FAMILIES["mixing"][4], TINY, work, 0) / "last.pt",
                         weights_only=True)
    assert ft_ckpt["train_config"]["init"] == str(pre / "last.pt")
    assert torch.equal(ft_ckpt["model"]["anchors"],
                       torch.load(pre / "last.pt", weights_only=True)["model"]["anchors"])
    mtime = (pre / "last.pt").stat().st_mtime
    row = experiments.run_family("main", TINY, tmp_path, work, out, seed=0, only=("synthetic",))[-1]
    assert row["name"] == "synthetic" and (pre / "last.pt").stat().st_mtime == mtime  # reused, not retrained


def test_report_loads_the_committed_results_and_cites_every_table(tmp_path):
    # results written by earlier versions still load
    for path in (RESULTS / "history" / "v0.3").glob("*.json"):
        shutil.copy(path, tmp_path / path.name)
    text = experiments.report(tmp_path)
    assert "## main (cpu budget), over seeds" in text
    for table in ("Table 2", "Table 3", "Table 4", "Fig. 4"):
        assert f"paper, {table}" in text, table
    assert "| paper: No attention | 0.42 |" in text  # Table 4's rows beside the ablations


def test_report_names_the_cpu_generation_only_where_every_row_has_it(tmp_path):
    metrics = {f"{m}_{i}s": float(i) for m in ("ade", "fde") for i in range(1, 5)} | {"n": 2907}
    row = {"name": "real", "metrics": metrics, "protocol": "mantra", "steps": 10, "train_seconds": 60.0,
           "budget": {"name": "cpu", "width": 128, "batch_size": 32},
           "hardware": {"cpu": "AMD EPYC", "cores": 2, "cpu_id": "family 26 model 2, avx512"}}
    mixed = row | {"name": "mixed"}
    main_json = tmp_path / "main-cpu.json"
    main_json.write_text(json.dumps({"family": "main", "budget": "cpu", "rows": [row, mixed]}))
    assert "Hardware: AMD EPYC (family 26 model 2, avx512), 2 cores" in experiments.report(tmp_path)
    older = mixed | {"hardware": {"cpu": "AMD EPYC", "cores": 2}}  # a row written before rows named it
    main_json.write_text(json.dumps({"family": "main", "budget": "cpu", "rows": [row, older]}))
    text = experiments.report(tmp_path)
    assert "Hardware: AMD EPYC, 2 cores" in text and "different machines" not in text


def test_report_tables_come_from_the_json(tmp_path):
    metrics = {f"{m}_{i}s": float(i) for m in ("ade", "fde") for i in range(1, 5)} | {"n": 2907}
    row = {"name": "mixed", "metrics": metrics, "protocol": "mantra", "steps": 10, "train_seconds": 60.0,
           "budget": {"name": "cpu", "width": 128, "batch_size": 32}, "hardware": {"cpu": "x", "cores": 2}}
    (tmp_path / "main-cpu.json").write_text(json.dumps({"family": "main", "budget": "cpu", "rows": [row]}))
    readme = tmp_path / "README.md.top"
    readme.write_text("# x\n<!-- results:main -->\nold\n<!-- /results:main -->\nend\n")
    text = experiments.report(tmp_path, readme)
    assert "| FDE 4s |" in text
    assert "| ours: mixed | 1.00 | 2.00 | 3.00 | 4.00 | 1.00 | 2.00 | 3.00 | 4.00 |" in text
    assert "| paper: ours mixed |" in text and "2.27" in text
    assert (tmp_path / "README.md").read_text() == text
    top = readme.read_text()
    assert "old" not in top and "| ours: mixed | 1.00" in top
    assert top.endswith("<!-- /results:main -->\nend\n")
    assert "over seeds" not in text  # one seed: no summary
    other = row | {"seed": 1, "metrics": metrics | {"fde_4s": 6.0, "ade_4s": 2.0}}
    (tmp_path / "main-cpu-seed1.json").write_text(json.dumps({"family": "main", "budget": "cpu", "seed": 1,
                                                              "rows": [other]}))
    text = experiments.report(tmp_path, readme)
    assert "| ours: mixed | 0, 1 | 5.00 (4.00–6.00) | 3.00 (2.00–4.00) |" in text
    assert "| ours: mixed | 0, 1 | 5.00 (4.00–6.00)" in readme.read_text()
    # beside real-only over the same seeds: the paired differences, and whether the ranges are apart
    real = [row | {"name": "real", "seed": s, "metrics": metrics | {"fde_4s": f}}
            for s, f in ((0, 4.5), (1, 6.5))]
    for seed, r in enumerate(real):
        path = tmp_path / ("main-cpu.json" if seed == 0 else "main-cpu-seed1.json")
        data = json.loads(path.read_text())
        path.write_text(json.dumps(data | {"rows": data["rows"] + [r]}))
    text = experiments.report(tmp_path)
    assert "| FDE 4s − real, per seed | ranges apart |" in text
    assert "| ours: mixed | 0, 1 | 5.00 (4.00–6.00) | 3.00 (2.00–4.00) | −0.50 / −0.50 | no |" in text
    assert "| ours: real | 0, 1 | 5.50 (4.50–6.50) | 4.00 (4.00–4.00) | – | – |" in text
    def rows(*fdes):
        return [{"seed": s, "metrics": {"fde_4s": f}} for s, f in enumerate(fdes)]

    assert experiments.paired(rows(2.4, 2.5), rows(2.7, 2.9, 2.8)) == ("−0.30 / −0.40", "yes")


def test_synthetic_sets_are_keyed_by_generator_version():
    """A new synthtraj version never reuses an older version's cached synthetic set or the runs trained on
    it; real-only runs keep their folders."""
    import synthtraj

    mixed = next(r for r in experiments.FAMILIES["main"] if r.name == "mixed")
    real = next(r for r in experiments.FAMILIES["main"] if r.name == "real")
    assert mixed.data_key().endswith(f"-v{synthtraj.__version__}")
    assert mixed.data_key() in mixed.key() and "-v" not in real.key()
    names = {r.name for r in experiments.FAMILIES["futures"]}
    keys = {r.data_key() for r in experiments.FAMILIES["futures"]}
    fam = experiments.FAMILIES["futures"]
    assert len(names) == len(fam) and len(keys) == len({r.generator for r in fam})  # each kind its own set


def test_learning_rate_rows_train_at_their_rate(tmp_path, tiny_data):
    """A row's own peak learning rate reaches the optimiser and names its run folder (runs at the budget's
    rate keep theirs)."""
    out, work = tiny_data["out"], tiny_data["work"]
    rows = experiments.run_family("mixing", TINY, tmp_path, work, out, seed=0, only=("mixed, lr 2e-3",))
    run = next(r for r in experiments.FAMILIES["mixing"] if r.name == "mixed, lr 2e-3")
    folder = experiments.run_folder(run, TINY, work, 0)
    assert folder.name.endswith("_lr0.002") and "lr" not in experiments.MIXED.key()
    assert torch.load(folder / "last.pt", weights_only=True)["train_config"]["lr"] == 2e-3
    assert rows[-1]["run"]["lr"] == 2e-3


def test_hardware_names_the_cpu_generation():
    """Two CPUs with one model name ("AMD EPYC") train the same seed to different numbers: rows say which."""
    hw = experiments.hardware()
    assert hw["cores"] >= 1 and hw["cpu"]
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists() and "cpu family" in cpuinfo.read_text():
        assert hw["cpu_id"].startswith("family ") and hw["cpu_id"].endswith("avx512")
