"""predictor.experiments on tiny shards: every row trained and evaluated, finished runs reused, the report."""

from __future__ import annotations

import json

from test_predictor_data import make_shards

from predictor import experiments
from predictor.experiments import Budget

TINY = Budget("tiny", width=8, steps=3, batch_size=4, synthetic=12, workers=0, precision="fp32")


def test_main_family_runs_resumes_and_reports(tmp_path, monkeypatch):
    real = make_shards(tmp_path / "real", 10, "kitti", n_futures=1)
    test = make_shards(tmp_path / "test", 9, "kitti", seed=5, n_futures=1)
    syn = make_shards(tmp_path / "syn", 12)
    monkeypatch.setattr(experiments, "kitti_shards", lambda kitti, work, split: real if split == "train" else test)
    monkeypatch.setattr(experiments, "synthetic_shards", lambda run, budget, kitti, work, seed: syn)
    out, work = tmp_path / "results", tmp_path / "work"

    rows = experiments.run_family("main", TINY, tmp_path, work, out, seed=0)
    names = [r["name"] for r in rows]
    assert names == ["constant velocity", "linear", "real", "synthetic", "mixed"]
    saved = json.loads((out / "main-tiny.json").read_text())
    assert [r["name"] for r in saved["rows"]] == names
    for r in saved["rows"]:
        assert r["metrics"]["n"] == 9 and r["protocol"] == "mantra"
        assert r["metrics"]["fde_4s"] >= r["metrics"]["fde_1s"] >= 0
    trained = [r for r in saved["rows"] if not r.get("baseline")]
    assert all(r["steps"] == 3 and r["train_seconds"] > 0 and r["hardware"]["cores"] for r in trained)
    assert trained[0]["train_samples"] == 10 and trained[2]["train_samples"] == 22  # real; real + synthetic

    # A second call reuses the finished runs (same numbers, no retraining).
    mtime = (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "last.pt").stat().st_mtime
    again = experiments.run_family("main", TINY, tmp_path, work, out, seed=0)
    assert [r["metrics"] for r in again] == [r["metrics"] for r in saved["rows"]]
    assert (experiments.run_folder(experiments.MIXED, TINY, work, 0) / "last.pt").stat().st_mtime == mtime
    # Losses' multimodality row is main's mixed run under another name.
    row = experiments.run_family("losses", TINY, tmp_path, work, out, seed=0, only=("multimodality",))[0]
    assert row["name"] == "multimodality" and row["metrics"] == saved["rows"][-1]["metrics"]
    # Rows of a family run piecewise (--only) accumulate in its JSON.
    experiments.run_family("losses", TINY, tmp_path, work, out, seed=0, only=("mse",))
    rows = json.loads((out / "losses-tiny.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["mse", "multimodality"]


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
    assert "old" not in top and "| ours: mixed | 1.00" in top and top.endswith("<!-- /results:main -->\nend\n")
    assert "over seeds" not in text  # one seed: no summary
    other = row | {"seed": 1, "metrics": metrics | {"fde_4s": 6.0, "ade_4s": 2.0}}
    (tmp_path / "main-cpu-seed1.json").write_text(json.dumps({"family": "main", "budget": "cpu", "seed": 1,
                                                              "rows": [other]}))
    text = experiments.report(tmp_path, readme)
    assert "| ours: mixed | 0, 1 | 5.00 (4.00–6.00) | 3.00 (2.00–4.00) |" in text
    assert "| ours: mixed | 0, 1 | 5.00 (4.00–6.00)" in readme.read_text()
