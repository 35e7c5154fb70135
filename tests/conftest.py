"""Shared fixtures.

Tests that need the real KITTI data take `kitti_root`. They skip, saying so, when SYNTHTRAJ_KITTI is unset,
and fail when it is set to a folder that is missing or holds no kitti_dataset.json: a mistyped path must not
turn the real-data tests into silent skips.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

KITTI_ENV = "SYNTHTRAJ_KITTI"


def kitti_folder_problem(root: Path) -> str | None:
    """Why `root` is not a MANTRA-format KITTI folder, or None when it is one."""
    if not root.is_dir():
        return f"{KITTI_ENV}={root}: no such folder"
    if not (root / "kitti_dataset.json").is_file():
        return f"{KITTI_ENV}={root}: the folder holds no kitti_dataset.json"
    return None


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The MANTRA-format KITTI folder named by SYNTHTRAJ_KITTI (.ci/run sets it)."""
    value = os.environ.get(KITTI_ENV, "")
    if not value:
        pytest.skip(f"needs the real KITTI data: set {KITTI_ENV} to a folder with kitti_dataset.json + maps/")
    root = Path(value)
    problem = kitti_folder_problem(root)
    if problem:
        pytest.fail(f"{problem} (unset {KITTI_ENV} to skip the KITTI tests)", pytrace=False)
    return root
