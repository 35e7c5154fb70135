"""Checks the predictor CLIs run once, before any work: every shard set they are given (manifest, integrity,
values), outputs that would land on their inputs, and process counts beyond the CPUs this process may use."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from pathlib import Path

from predictor.errors import PredictorError
from synthtraj.shards import verify_dirs


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask; os.cpu_count where there is none)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cap_to_cpus(value: int, option: str) -> int:
    """`value` (threads or worker processes) at most the CPUs available, with a one-line note on stderr when
    it is lowered."""
    cpus = available_cpus()
    if value > cpus:
        print(f"note: {option} {value} capped at {cpus}, the CPUs available to this process", file=sys.stderr)
        return cpus
    return value


def check_shard_sets(sets: dict[str, Iterable[str]]) -> int:
    """`verify_dirs` of every shard set, named by its option (e.g. {"--shards": [...], "--val-shards": [...]}),
    before the first step: manifest, each shard's size, sha256, summary, and every sample's values. Returns the
    samples checked; ShardError (one line naming the option, file and sample) otherwise."""
    return sum(verify_dirs(list(dirs), option) for option, dirs in sets.items() if dirs)


def refuse_inside(out: str | os.PathLike, option: str, inputs: dict[str, Iterable[str]]) -> None:
    """PredictorError when output `out` (a folder or file; symlinks resolved) is one of the input paths or lies
    inside one (`inputs`: option -> paths)."""
    target = Path(out).resolve()
    for name, paths in inputs.items():
        for p in paths:
            src = Path(p).resolve()
            if target == src or target.is_relative_to(src):
                raise PredictorError(f"{option} {out}: lies inside the input {name} {p}; write it elsewhere")
