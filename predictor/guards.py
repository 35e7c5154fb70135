"""Checks the predictor CLIs run once, before any work: every shard set they are given (manifest, integrity,
values), outputs that would land on their inputs, and process counts beyond the CPUs this process may use
(the last two are synthtraj.safety's, the rules every synthtraj command follows)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable

from synthtraj.safety import available_cpus, cap_workers, check_outputs
from synthtraj.store.shards import verify_dirs

__all__ = ["available_cpus", "cap_to_cpus", "check_shard_sets", "refuse_inside"]


def cap_to_cpus(value: int, option: str) -> int:
    """`value` (threads or worker processes) at most the CPUs available, with a one-line note on stderr when
    it is lowered."""
    n, note = cap_workers(value, option)
    if note:
        print(f"note: {note}", file=sys.stderr)
    return n


def check_shard_sets(sets: dict[str, Iterable[str]]) -> int:
    """`verify_dirs` of every shard set, named by its option (e.g. {"--shards": [...], "--val-shards":
    [...]}), before the first step: manifest, each shard's size, sha256, summary, and every sample's values.
    Returns the samples checked; ShardError (one line naming the option, file and sample) otherwise."""
    return sum(verify_dirs(list(dirs), option) for option, dirs in sets.items() if dirs)


def refuse_inside(out: str | os.PathLike, option: str, inputs: dict[str, Iterable[str]]) -> None:
    """SynthtrajError when output `out` (a file, or a folder the run adds files to; symlinks resolved) is one
    of the input paths or lies inside one (`inputs`: option -> paths)."""
    check_outputs([p for paths in inputs.values() for p in paths], files={option: out})
