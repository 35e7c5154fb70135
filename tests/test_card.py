"""The product card's commands, run as written in a fresh folder (tiny sizes: --n 100 samples, and a step
limit added to train): fit-chain writes chain.npz here, generate and inspect take shards/, train writes a
run folder under runs/ and names its checkpoint in its last line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from test_cli_chain import _videos
from test_kitti import write_kitti_folder

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    p = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, (args, p.stdout[-2000:], p.stderr[-2000:])
    return p


def _synthtraj() -> list[str]:
    script = Path(sys.executable).parent / "synthtraj"
    return [str(script)] if script.exists() else [sys.executable, "-m", "synthtraj.cli"]


def test_the_cards_commands_as_written(tmp_path):
    write_kitti_folder(tmp_path / "kitti", videos=_videos())
    p = _run([*_synthtraj(), "fit-chain", "kitti/"], tmp_path)
    assert (tmp_path / "chain.npz").is_file() and p.stdout.strip().splitlines()[-1] == "wrote chain.npz"

    _run([*_synthtraj(), "generate", "-o", "shards/", "--n", "100", "--branching", "5"], tmp_path)
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert manifest["count"] == 100 and manifest["metadata"]["generator_config"]["branching"] == 5

    p = _run([*_synthtraj(), "inspect", "shards/"], tmp_path)
    assert "100" in p.stdout

    p = _run([sys.executable, "-m", "predictor.train", "--shards", "shards/", "--max-steps", "1"], tmp_path)
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1 and (runs[0] / "last.pt").is_file() and (runs[0] / "config.toml").is_file()
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == f"wrote {Path('runs') / runs[0].name / 'last.pt'}"
    record = json.loads(lines[-2])  # valid JSON (no Infinity), on a line of its own
    assert record["step"] == 1 and record["best_metric"] is None
    assert "loading shards" in p.stderr and "fitting the mlp prior" in p.stderr
    assert "1/1" in p.stderr  # the bar counts the steps the run makes, not the epoch's batches
