"""The sub-package layout (issue 40): every module's old name imports, as the very module at its new
place; the public API imports as before."""

import importlib
import subprocess
import sys

import pytest

import synthtraj

OLD = [
    "av2",
    "bank",
    "c2st",
    "chain",
    "codec",
    "compare",
    "drawing",
    "engines",
    "files",
    "foxglove",
    "inspection",
    "kitti",
    "mapfit",
    "maps",
    "mcap_writer",
    "outdir",
    "sample",
    "samples",
    "shards",
    "tracks",
]


@pytest.mark.parametrize("name", OLD)
def test_old_module_names_are_the_moved_modules(name):
    new = importlib.import_module(f"synthtraj.{synthtraj.MOVED[name]}.{name}")
    assert importlib.import_module(f"synthtraj.{name}") is new
    assert getattr(synthtraj, name) is new
    assert new.__name__ == new.__spec__.name == f"synthtraj.{synthtraj.MOVED[name]}.{name}"


def test_old_import_forms_in_a_fresh_interpreter():
    code = ("import synthtraj.chain as c; from synthtraj.shards import ShardReader; "
            "from synthtraj import compare; from synthtraj import fit_chain, write_samples, WorldMap; "
            "import synthtraj.generator.chain as g; import synthtraj.store.shards as s; "
            "import synthtraj.reports.compare as r; "
            "assert c is g and ShardReader is s.ShardReader and compare is r; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_moved_modules_are_not_left_behind():
    from pathlib import Path

    top = Path(synthtraj.__file__).parent
    assert not [n for n in OLD if (top / f"{n}.py").exists()]
