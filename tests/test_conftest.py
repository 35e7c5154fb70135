"""The KITTI fixture: skip with a reason when SYNTHTRAJ_KITTI is unset, fail when it names a bad folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
PROBE = "def test_probe(kitti_root):\n    assert (kitti_root / 'kitti_dataset.json').is_file()\n"


def run_probe(tmp_path: Path, kitti: str | None) -> subprocess.CompletedProcess:
    """Run pytest on a one-test file that takes `kitti_root`, with this suite's conftest."""
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = {k: v for k, v in os.environ.items() if k != "SYNTHTRAJ_KITTI"}
    if kitti is not None:
        env["SYNTHTRAJ_KITTI"] = kitti
    cmd = [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tmp_path)]
    return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
                          check=False)


def test_unset_skips_and_names_the_variable(tmp_path):
    res = run_probe(tmp_path, None)
    assert res.returncode == 0, res.stdout
    assert "1 skipped" in res.stdout
    assert "SYNTHTRAJ_KITTI" in res.stdout  # the -rs summary carries the reason


@pytest.mark.parametrize("case", ["missing", "no-json"])
def test_bad_folder_fails(tmp_path, case):
    folder = tmp_path / "kitti"
    if case == "no-json":
        (folder / "maps").mkdir(parents=True)
    probe = tmp_path / "probe"
    probe.mkdir()
    res = run_probe(probe, str(folder))
    assert res.returncode == 1, res.stdout
    assert "skipped" not in res.stdout
    assert "1 error" in res.stdout
    reason = "no such folder" if case == "missing" else "no kitti_dataset.json"
    assert f"SYNTHTRAJ_KITTI={folder}" in res.stdout and reason in res.stdout


def test_good_folder_passes(tmp_path):
    folder = tmp_path / "kitti"
    folder.mkdir()
    (folder / "kitti_dataset.json").write_text("{}")
    probe = tmp_path / "probe"
    probe.mkdir()
    res = run_probe(probe, str(folder))
    assert res.returncode == 0 and "1 passed" in res.stdout, res.stdout
