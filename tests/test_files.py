"""files.atomic_write: whole file or nothing, temp names unique per writer, no temp left on failure."""

from __future__ import annotations

import pytest

from synthtraj.store.files import atomic_write, is_temp_of, temp_name, write_atomic


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("old")
    write_atomic(p, "new text")
    assert p.read_text() == "new text" and sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]
    write_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"


def test_atomic_write_failure_keeps_old_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.bin"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_write(p) as f:
        f.write(b"half")
        raise RuntimeError("disk on fire")
    assert p.read_bytes() == b"old" and sorted(x.name for x in tmp_path.iterdir()) == ["a.bin"]


def test_temp_names_unique_and_recognised(tmp_path):
    names = {temp_name(tmp_path / "shard-000001.mcap").name for _ in range(100)}
    assert len(names) == 100 and all(is_temp_of(n, "shard-000001.mcap") for n in names)
    assert not is_temp_of("shard-000001.mcap", "shard-000001.mcap")
