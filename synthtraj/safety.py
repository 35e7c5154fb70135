"""Guards every synthtraj command shares: outputs that would land on their own inputs, the CPUs a run may use,
JSON nested too deeply to parse, and a stderr that can no longer be written.

`check_outputs` refuses an output path that is an input, lies inside an input folder, or (for output folders)
holds an input, with symbolic links resolved. The CLI calls it once per command before anything runs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

from synthtraj.errors import SynthtrajError


def _real(path: str | os.PathLike) -> Path:
    """`path` absolute with every symbolic link of its existing part resolved."""
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_outputs(
    inputs: Iterable[str | os.PathLike | None],
    files: Mapping[str, str | os.PathLike | None] | None = None,
    folders: Mapping[str, str | os.PathLike | None] | None = None,
) -> None:
    """Refuse (SynthtrajError naming the flag) an output that would write over an input.

    inputs: paths read (files or folders; None skipped); files: {flag: output file}; folders: {flag: output
    folder, which the run may clear}. An output file must not be an input nor lie inside an input folder; an
    output folder must not be an input, lie inside one, nor hold one."""
    ins = [(p, _real(p)) for p in inputs if p is not None]
    outs = [(flag, p, False) for flag, p in (files or {}).items()]
    outs += [(flag, p, True) for flag, p in (folders or {}).items()]
    for flag, out, is_folder in outs:
        if out is None:
            continue
        real = _real(out)
        for given, src in ins:
            if real == src:
                raise SynthtrajError(f"{flag} {out}: is the input {given}; write elsewhere")
            if _inside(real, src):
                raise SynthtrajError(f"{flag} {out}: lies inside the input folder {given}; write elsewhere")
            if is_folder and _inside(src, real):
                raise SynthtrajError(f"{flag} {out}: holds the input {given}; write elsewhere")


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the platform has one)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cap_workers(n: int, flag: str = "--workers") -> tuple[int, str | None]:
    """(workers, note): `n` capped at the CPUs available, with a one-line note when capped."""
    cpus = available_cpus()
    if n <= cpus:
        return n, None
    return cpus, f"{flag} {n}: capped at the {cpus} CPUs available"


def loads_json(text: str | bytes) -> object:
    """json.loads with nesting too deep for the parser (a RecursionError) as a ValueError; the caller names
    the file."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("JSON nested too deeply to read") from None


class SafeStderr:
    """A text stream over stderr that stops writing, silently, once stderr fails (a full disk, a closed pipe):
    a run's progress must not end the run. `broken` tells whether that happened."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.broken = False

    def write(self, s: str) -> int:
        if not self.broken:
            try:
                self.stream.write(s)
                self.stream.flush()
            except (OSError, ValueError):
                self.broken = True
        return len(s)

    def flush(self) -> None:
        if not self.broken:
            try:
                self.stream.flush()
            except (OSError, ValueError):
                self.broken = True

    def isatty(self) -> bool:
        try:
            return self.stream.isatty()
        except (OSError, ValueError):
            return False

    def fileno(self) -> int:
        return self.stream.fileno()
