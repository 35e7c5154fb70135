"""Click option types shared by the synthtraj and predictor commands: every value is checked while the command
line is parsed, so a bad one ends as `error: Invalid value for '--flag': …` (exit 2) before anything runs or is
written. Floats must be finite, integers stay inside a documented range, output paths must be writable places
that are not device nodes, folders or the empty string."""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import click

# Documented maxima (also checked by the library's config dataclasses)
MAX_CLUSTERS = 1000  # chain clusters C: the transition tables hold states x C counts
CLUSTERS = 80  # the default C (the paper's is 40; data/README.md "Clusters" measures both)
MAX_BRANCHING = 20  # forks/crossroads per map (paper: 5); memory grows with it
MAX_LANE_WIDTH = 30.0  # m per lane; the map is 180 m wide
MAX_SIDEWALK = 10.0  # m, widest sidewalk
MAX_BANK_SIZE = 16384  # chain walks of a run's bank: 16384 x 400 steps is ~410 MiB per process
MAX_CELL_HOLES = 9.0  # x the cell-hole probabilities: the largest default (0.11) stays below 1
MAX_LATERAL_ACCEL = 20.0  # m/s2, most lateral acceleration of a turn onto a fork (2 g: any car is below)
MAX_WORKERS = 256  # processes of a local pool, DataLoader workers
MAX_THREADS = 1024  # torch CPU threads

SEED_MAX = 2**63 - 1  # numpy's SeedSequence takes any int >= 0; int64 keeps seeds portable (JSON, torch)
SEED32_MAX = 2**32 - 1  # what np.random.seed and scikit-learn's random_state accept


class Finite(click.FloatRange):
    """A finite float (no nan, inf) inside [min, max] (bounds optional, either may be open)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        rv = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{rv} is not a finite number.", param, ctx)
        return super().convert(rv, param, ctx)


class LaneProbs(click.ParamType):
    """Lane counts of the vehicle's road: "paper" (one or two lanes, --two-lane-prob), "kitti" (1..8 lanes fitted
    to KITTI's road widths) or comma-separated probabilities of 1, 2, ... lanes that sum to 1. Converts to a tuple
    (empty for "paper")."""

    name = "lanes"

    def convert(self, value, param, ctx):
        from synthtraj.errors import SynthtrajError
        from synthtraj.samples import KITTI_LANES, GeneratorConfig

        if isinstance(value, tuple):
            return value
        if value == "paper":
            return ()
        if value == "kitti":
            return KITTI_LANES
        try:
            probs = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            self.fail(f"{value!r} is not 'paper', 'kitti' or comma-separated probabilities.", param, ctx)
        try:  # the rule lives in GeneratorConfig.validate
            GeneratorConfig(lane_probs=probs).validate()
        except SynthtrajError as e:
            self.fail(str(e).removeprefix("--lanes: "), param, ctx)  # the flag is named by click
        return probs


def seed_type(maximum: int = SEED_MAX) -> click.IntRange:
    """A seed: an integer in 0..maximum."""
    return click.IntRange(0, maximum)


def _not_empty(value, param, ctx, kind: click.ParamType) -> Path:
    if isinstance(value, Path):
        return value
    if str(value) == "":
        kind.fail("the path is empty.", param, ctx)
    return Path(value)


class OutputFile(click.ParamType):
    """A file to write (atomically, next to it): not empty, not a folder, not a device node or other special
    file (a temp name renamed over it would replace the node), and its folder must exist."""

    name = "file"

    def convert(self, value, param, ctx):
        path = _not_empty(value, param, ctx, self)
        try:
            st = os.stat(path)
        except FileNotFoundError:
            st = None
        except OSError as e:
            self.fail(f"{path}: {e.strerror}.", param, ctx)
        if st is not None and stat.S_ISDIR(st.st_mode):
            self.fail(f"{path} is a folder, not a file.", param, ctx)
        if st is not None and not stat.S_ISREG(st.st_mode):
            self.fail(f"{path} exists and is not a regular file.", param, ctx)
        parent = path.parent
        if not parent.is_dir():
            self.fail(f"{path}: folder {parent} does not exist.", param, ctx)
        return path


class OutputDir(click.ParamType):
    """A folder to write into (created when missing): not empty, and not an existing file or special file."""

    name = "folder"

    def convert(self, value, param, ctx):
        path = _not_empty(value, param, ctx, self)
        if path.is_file():
            self.fail(f"{path} is a file, not a folder.", param, ctx)
        if path.exists() and not path.is_dir():
            self.fail(f"{path} exists and is not a folder.", param, ctx)
        for up in path.parents:  # a file where a folder of the path should be
            if up.exists():
                if not up.is_dir():
                    self.fail(f"{path}: {up} is not a folder.", param, ctx)
                break
        return path


class InputPath(click.ParamType):
    """A path to read: not the empty string (which would mean the current folder)."""

    name = "path"

    def convert(self, value, param, ctx):
        return _not_empty(value, param, ctx, self)
