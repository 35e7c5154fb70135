"""The output folder of a run (generate, convert): its lock, its preparation, and the run's plan.

- `OutputLock`: an exclusive `fcntl.flock` on `OUTPUT/.lock`, held for the whole run. A second run on the same
  folder (any options, --overwrite included) is refused with one line before it touches anything.
- `prepare_output`: checks the folder and the options first, and deletes only after every check passed.
- The plan (`.plan.json`, written before the first shard) records what the run is a function of; each finished
  shard's manifest entry (with the sha256 of the bytes the run wrote) is appended to the journal
  (`.done.jsonl`) as it lands. `--resume` keeps exactly the shards whose journal entry matches the file on
  disk, and rewrites the others. Both files are validated before use; a corrupt one is an error naming it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from pathlib import Path

from synthtraj.errors import ShardError
from synthtraj.store.files import TMP_SUFFIX, write_atomic

MANIFEST = "manifest.json"
PLAN = ".plan.json"  # written first by `generate`, removed when the manifest is written
JOURNAL = ".done.jsonl"  # one manifest entry per finished shard, appended as each lands
LOCK = ".lock"
STATE_FILES = (MANIFEST, PLAN, JOURNAL, LOCK)


def is_ours(name: str) -> bool:
    """A file this package writes into a shard directory, or the temp name of one."""
    if name.endswith(TMP_SUFFIX) and name.startswith("."):
        name = name[1:].rsplit(".", 3)[0]  # .NAME.PID.RANDOM.tmp -> NAME
    return (name.startswith("shard-") and name.endswith(".mcap")) or name in STATE_FILES


class OutputLock:
    """Exclusive lock on a run's output folder (created if missing): `with OutputLock(d, option): ...`.
    ShardError (one line) if another process holds it. The lock file is removed on release, and a folder the
    lock created is removed again when the run fails before writing anything into it."""

    def __init__(self, directory: str | os.PathLike, option: str = "-o/--output") -> None:
        self.directory, self.option = Path(directory), option
        self._fd: int | None = None

    def __enter__(self) -> OutputLock:  # noqa: PYI034
        d = self.directory
        if d.exists() and not d.is_dir():
            raise ShardError(f"{self.option} {d}: exists and is not a directory")
        path = d / LOCK
        self._created = not d.exists()
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise ShardError(f"{self.option} {d}: cannot write there ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            same = os.fstat(fd).st_ino == os.stat(path).st_ino  # not a lock file its last holder just removed
        except OSError:
            same = False
        if not same:
            os.close(fd)
            raise ShardError(f"{self.option} {d}: another synthtraj run is writing there (it holds {path})")
        self._fd = fd
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._fd is not None:
            (self.directory / LOCK).unlink(missing_ok=True)  # still held: no one else can have locked it
            os.close(self._fd)
            self._fd = None
            if self._created and exc_type is not None:
                with contextlib.suppress(OSError):  # only if empty
                    self.directory.rmdir()


def prepare_output(directory: str | os.PathLike, resume: bool = False, overwrite: bool = False,
                   option: str = "-o/--output", check=None) -> Path:
    """Check, then clear, an output folder the caller holds the OutputLock of. A non-empty one needs `resume`
    (keep finished shards) or `overwrite` (delete this package's files; refuse when others are there).
    `check(directory)`, if given, runs after these checks and before anything is deleted (the resume options
    check). Removes the temps of killed writers. ShardError naming the folder otherwise."""
    if resume and overwrite:
        raise ShardError("--resume and --overwrite exclude each other")
    d = Path(directory)
    names = sorted(p.name for p in d.iterdir() if p.name != LOCK)
    if names and not (resume or overwrite):
        raise ShardError(f"{option} {d}: directory is not empty; pass --resume to finish an interrupted run "
                         f"or --overwrite to replace it")
    others = [n for n in names if not is_ours(n)]
    if others:
        flag = "--overwrite" if overwrite else "--resume"
        raise ShardError(f"{option} {d}: {flag} refuses, it holds files synthtraj did not write "
                         f"({', '.join(others[:3])})")
    links = [n for n in names if (d / n).is_symlink()]
    if links:
        raise ShardError(f"{option} {d}: holds symbolic links ({', '.join(links[:3])}); "
                         "synthtraj writes none")
    if check is not None:
        check(d)
    if overwrite:
        for n in names:
            (d / n).unlink(missing_ok=True)
    remove_temps(d)
    return d


def remove_ours(directory: Path) -> None:
    """Undo a run that failed (under its OutputLock): this package's files in `directory` (shards, plan,
    journal, manifest, temps) go; anything else stays."""
    for p in directory.iterdir():
        if p.name != LOCK and is_ours(p.name):
            p.unlink(missing_ok=True)


def remove_temps(directory: Path) -> None:
    """Delete the temp files of this package's writers in `directory` (left by killed writers; call it only
    under the folder's OutputLock, once no writer of this run is alive)."""
    for p in directory.iterdir():
        if p.name.endswith(TMP_SUFFIX) and is_ours(p.name):
            p.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------- plan
def write_plan(directory: Path, metadata: dict, shards: int, schema_version: int) -> None:
    """Start a run: the plan, and an empty journal."""
    plan = {"metadata": metadata, "shards": shards, "schema_version": schema_version}
    write_atomic(directory / PLAN, json.dumps(plan, sort_keys=True) + "\n")
    write_atomic(directory / JOURNAL, "")


def read_plan(directory: Path) -> dict | None:
    """The plan of an interrupted run ({metadata, shards}), None when there is none; ShardError naming the
    file when it is not a valid plan."""
    path = directory / PLAN
    if not path.is_file():
        return None
    try:
        plan = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ShardError(f"{path}: corrupt plan ({e}); use --overwrite") from None
    if not (isinstance(plan, dict) and isinstance(plan.get("metadata"), dict) and _is_int(plan.get("shards"))
            and plan["shards"] >= 1):
        raise ShardError(f"{path}: not a synthtraj plan (needs metadata {{...}} and shards >= 1); "
                         "use --overwrite")
    return plan


def append_journal(directory: Path, entry: dict) -> None:
    """Record one finished shard's manifest entry (one line, flushed to disk before the next shard counts)."""
    with open(directory / JOURNAL, "a") as f:
        f.write(json.dumps(entry, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_journal(directory: Path) -> list[dict]:
    """The journal's valid entries (a torn or malformed line, e.g. from a kill mid-append, is skipped: its
    shard is rewritten)."""
    path = directory / JOURNAL
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if isinstance(e, dict) and valid_entry(e):
            out.append(e)
    return out


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def valid_entry(e: dict) -> bool:
    """Whether a manifest/journal shard entry has the schema {file, first_index, count, bytes, sha256}."""
    return (isinstance(e.get("file"), str) and e["file"].startswith("shard-") and e["file"].endswith(".mcap")
            and "/" not in e["file"] and _is_int(e.get("first_index")) and e["first_index"] >= 0
            and _is_int(e.get("count")) and e["count"] >= 0 and _is_int(e.get("bytes")) and e["bytes"] > 0
            and isinstance(e.get("sha256"), str) and len(e["sha256"]) == 64)


def finish_plan(directory: Path) -> None:
    """The manifest is written: plan and journal go."""
    (directory / PLAN).unlink(missing_ok=True)
    (directory / JOURNAL).unlink(missing_ok=True)
