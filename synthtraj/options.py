"""Click option types shared by the synthtraj and predictor commands: every value is checked while the command
line is parsed, so a bad one ends as `error: Invalid value for '--flag': …` (exit 2) before anything runs or
is written. Floats must be finite, integers stay inside a documented range, output paths must be writable
places that are not device nodes, folders or the empty string."""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import click

from synthtraj.limits import (  # re-exported: the size constants' home is synthtraj.limits
    CLUSTERS,
    MAX_BANK_SIZE,
    MAX_CLUSTERS,
    MAX_THREADS,
    MAX_WORKERS,
    SEED32_MAX,
    SEED_MAX,
)

__all__ = ["CLUSTERS", "MAX_BANK_SIZE", "MAX_CLUSTERS", "MAX_THREADS", "MAX_WORKERS", "SEED32_MAX",
           "SEED_MAX", "Finite", "InputPath", "OutputDir", "OutputFile", "seed_type"]


class Finite(click.FloatRange):
    """A finite float (no nan, inf) inside [min, max] (bounds optional, either may be open)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        rv = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{rv} is not a finite number.", param, ctx)
        return super().convert(rv, param, ctx)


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
