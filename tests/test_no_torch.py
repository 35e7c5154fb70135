"""synthtraj never imports torch (the dataset builder stays light): every module, its CLI included."""

from __future__ import annotations

import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import synthtraj


def _run_python(code: str) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter that imports this checkout's packages."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, env=env,
                          timeout=120)


def test_importing_synthtraj_never_imports_torch():
    modules = sorted(m.name for m in pkgutil.walk_packages(synthtraj.__path__, "synthtraj."))
    assert "synthtraj.cli" in modules and "synthtraj.generator.samples" in modules
    code = (f"import sys; import {', '.join(modules)}; "
            "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')); print(bad)")
    p = _run_python(code)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "[]", p.stdout


def test_predictor_without_torch_says_how_to_install_it():
    """python -m predictor.train without torch: one `error:` line naming the extra, exit 2, no traceback."""
    code = ("import sys, runpy; sys.modules['torch'] = None; sys.argv = ['-m', '--help']; "
            "runpy.run_module('predictor.train', run_name='__main__', alter_sys=True)")
    p = _run_python(code)
    assert p.returncode == 2, p.stderr[-2000:]
    assert p.stderr.strip().splitlines() == [
        "error: the predictor needs PyTorch: pip install '.[train]' (or pip install 'synthtraj[train]')"]
    assert p.stdout == ""
