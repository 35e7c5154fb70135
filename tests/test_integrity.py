"""Integrity end to end: bit flips caught by any MCAP reader, readers verify by default, --resume keeps only
shards with the bytes the run wrote, one run per output folder, the state files validated, the chunk
shuffle."""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from predictor.data import ShardDataset
from synthtraj.errors import ShardError, SynthtrajError
from synthtraj.generator.chain import default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.samples import GeneratorConfig
from synthtraj.reports.inspection import check_dir
from synthtraj.store.outdir import JOURNAL, LOCK, PLAN, OutputLock
from synthtraj.store.shards import MANIFEST, ShardReader, ShardWriter, shard_name

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_shards import make_sample

SMALL = GeneratorConfig(branching=2)


def write_dir(d, n: int, shard_size: int):
    """A shard directory of make_sample(0..n-1)."""
    d.mkdir()
    with ShardWriter(d, shard_size=shard_size) as w:
        for i in range(n):
            w.write(make_sample(i))
    return d


def listing(d) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_bit_flips_in_chunks_detected_by_plain_mcap_reader(tmp_path):
    d = write_dir(tmp_path / "ds", 16, shard_size=16)
    data = (d / shard_name(0)).read_bytes()
    chunks = make_reader(io.BytesIO(data)).get_summary().chunk_indexes
    ref = [m.data for _, _, m in make_reader(io.BytesIO(data), validate_crcs=True).iter_messages()]
    rng = np.random.default_rng(0)
    detected = silent = 0
    flips = 300
    for _ in range(flips):
        c = chunks[rng.integers(len(chunks))]
        end = c.chunk_start_offset + c.chunk_length
        pos = int(rng.integers(end - c.compressed_size, end))  # a byte of the chunk's compressed data
        b = bytearray(data)
        b[pos] ^= 1 << int(rng.integers(8))
        try:
            reader = make_reader(io.BytesIO(bytes(b)), validate_crcs=True)
            out = [m.data for _, _, m in reader.iter_messages()]
        except Exception:  # noqa: BLE001 (any error of the plain reader counts as detected)
            detected += 1
            continue
        silent += out != ref
    assert silent == 0 and detected >= 0.99 * flips


def test_readers_verify_by_default(tmp_path):
    d = write_dir(tmp_path / "ds", 10, shard_size=10)
    f = d / shard_name(0)
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x10  # a byte of the map chunk
    f.write_bytes(bytes(b))
    with pytest.raises(ShardError, match="sha256"):
        ShardReader(d)[0]
    with pytest.raises(ShardError, match="sha256"):
        ShardDataset(d)
    ShardReader(d, verify=False)  # an explicit opt-out opens; the zstd checksum still guards each chunk
    with pytest.raises(ShardError, match="corrupt"):
        list(ShardReader(d, verify=False))


def test_resume_rewrites_a_corrupted_finished_shard(tmp_path):
    chain = default_chain()
    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(a, 40, SMALL, chain, seed=5, shard_size=10, workers=1)
    generate_dataset(b, 40, SMALL, chain, seed=5, shard_size=10, workers=1)
    # an interrupted run: plan and journal as they were after every shard landed, manifest not yet written
    manifest = json.loads((b / MANIFEST).read_text())
    (b / MANIFEST).unlink()
    (b / PLAN).write_text(json.dumps({"metadata": manifest["metadata"], "shards": 4, "schema_version": 1}))
    with pytest.raises(ShardError, match="schema version 1; this synthtraj writes version 2"):
        generate_dataset(b, 40, SMALL, chain, seed=5, shard_size=10, workers=1, resume=True)  # never mixed
    (b / PLAN).write_text(json.dumps({"metadata": manifest["metadata"], "shards": 4, "schema_version": 2}))
    (b / JOURNAL).write_text("".join(json.dumps(e) + "\n" for e in manifest["shards"]) + '{"torn')
    f = b / shard_name(2)
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x04  # one bit of a finished shard
    f.write_bytes(bytes(data))
    kept = (b / shard_name(0)).stat().st_mtime_ns
    generate_dataset(b, 40, SMALL, chain, seed=5, shard_size=10, workers=1, resume=True)
    assert listing(a) == listing(b) and check_dir(b) == []
    assert (b / shard_name(0)).stat().st_mtime_ns == kept  # intact shards are kept
    # the same on a complete run: the manifest's sha256 is the record
    f.write_bytes(bytes(data))
    generate_dataset(b, 40, SMALL, chain, seed=5, shard_size=10, workers=1, resume=True)
    assert listing(a) == listing(b)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "synthtraj.cli", *args]


def test_concurrent_runs_on_one_folder(tmp_path):
    out, ref = tmp_path / "out", tmp_path / "ref"
    gen = ["generate", "--n", "120", "--shard-size", "10", "--seed", "2", "--workers", "1", "--branching",
           "2"]
    first = subprocess.Popen(_cli(*gen, "-o", str(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not (out / LOCK).exists() and time.time() < deadline:
        time.sleep(0.01)
    first.send_signal(signal.SIGSTOP)  # keep it mid-run (holding the lock) while the others try
    for extra in (["--resume"], ["--overwrite"], ["--seed", "3", "--resume"]):
        second = subprocess.run(_cli(*gen, "-o", str(out), *extra), capture_output=True, text=True,
                                check=False)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert "another synthtraj run" in lines[0], second.stderr
    first.send_signal(signal.SIGCONT)
    assert first.wait(timeout=300) == 0, first.stderr.read()
    subprocess.run(_cli(*gen, "-o", str(ref)), check=True, capture_output=True)
    assert listing(out) == listing(ref) and check_dir(out) == []


def test_lock_is_exclusive_and_released(tmp_path):
    with OutputLock(tmp_path / "o"), pytest.raises(ShardError, match="another synthtraj run"), \
            OutputLock(tmp_path / "o"):
        pass
    assert not (tmp_path / "o" / LOCK).exists()
    with OutputLock(tmp_path / "o"):
        pass


@pytest.mark.parametrize("edit, match", [
    (lambda m: m["shards"][0].update(first_index=0.0), "inconsistent shard entry"),
    (lambda m: m["shards"][0].update(count=10.0), "inconsistent shard entry"),
    (lambda m: m["shards"][0].update(count=True), "inconsistent shard entry"),
    (lambda m: m.update(count=20.5), "corrupt manifest"),
    (lambda m: m.update(shards={}), "corrupt manifest"),
    (lambda m: m["shards"].append("x"), "inconsistent shard entry"),
])
def test_manifest_types_are_checked(tmp_path, edit, match):
    d = write_dir(tmp_path / "ds", 20, shard_size=10)
    m = json.loads((d / MANIFEST).read_text())
    edit(m)
    (d / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(ShardError, match=match):
        ShardReader(d)
    res = subprocess.run(_cli("inspect", str(d)), capture_output=True, text=True, check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith("error: ")


@pytest.mark.parametrize("text", ["{not json", "[]", '{"metadata": {}, "shards": 1.0}', '{"shards": 2}'])
def test_corrupt_plan_is_one_line(tmp_path, text):
    out = tmp_path / "o"
    out.mkdir()
    (out / PLAN).write_text(text)
    before = listing(out)
    res = subprocess.run(_cli("generate", "-o", str(out), "--n", "4", "--resume"), capture_output=True,
                         text=True, check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and ".plan.json" in res.stderr, res.stderr
    assert listing(out) == before


@pytest.mark.parametrize("n, shard_size, match",
                         [(10**12, 1000, "shard files"), (10**30, 1000, "9223372036854775808")])
def test_impossible_sizes_refused_at_once(tmp_path, n, shard_size, match):
    with pytest.raises(SynthtrajError, match=match):
        generate_dataset(tmp_path / "o", n, SMALL, default_chain(), shard_size=shard_size)
    assert not (tmp_path / "o").exists()


def test_foxglove_view_and_doctor(tmp_path):
    import shutil

    from mcap_protobuf.decoder import DecoderFactory

    from synthtraj.reports.foxglove import export

    d = write_dir(tmp_path / "ds", 12, shard_size=10)
    view = tmp_path / "view.mcap"
    assert export(d, view, n=4) == 4
    with open(view, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        summary = r.get_summary()
        names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert names == {"/tf": "foxglove.FrameTransform", "/map": "foxglove.Grid",
                         "/image": "foxglove.RawImage", "/trajectories": "foxglove.SceneUpdate"}
        got = list(r.iter_decoded_messages())
    picks = [0, 4, 7, 11]  # evenly spaced over 12
    times = sorted({m.log_time for _, _, m, _ in got})
    assert times == [t * 1_000_000_000 for t in range(4)]
    for _, channel, message, msg in got:
        s = make_sample(picks[message.log_time // 1_000_000_000])
        if channel.topic == "/map":
            rgba = np.frombuffer(msg.data, np.uint8).reshape(360, 360, 4)
            assert msg.column_count == 360 and msg.cell_size.x == 0.5 and msg.pose.position.x == -90
            np.testing.assert_array_equal(rgba[s.map == 1][:, :3],
                                          np.broadcast_to([128, 0, 128], (int((s.map == 1).sum()), 3)))
        elif channel.topic == "/trajectories":
            lines = msg.entities[0].lines
            assert len(lines) == 1 + len(s.futures)
            past = np.array([[p.x, p.y] for p in lines[0].points])
            np.testing.assert_allclose(past, s.past, atol=1e-5)
            np.testing.assert_allclose([[p.x, p.y] for p in lines[-1].points], s.futures[-1], atol=1e-5)
    doctor = shutil.which("pymcap-cli") or shutil.which("pymcap-cli", path=str(Path(sys.executable).parent))
    if doctor is None:
        pytest.skip("pymcap-cli is not installed")
    for f in (view, d / shard_name(0)):
        res = subprocess.run([doctor, "doctor", str(f)], capture_output=True, text=True, check=False)
        assert res.returncode == 0 and "error" not in res.stdout.lower().split("passed")[0], res.stdout


def test_run_that_never_started_leaves_nothing(tmp_path):
    def unreachable(args, shards):
        raise SynthtrajError("--address 127.0.0.1:1: cannot start or reach Ray")
        yield  # a generator, like RayEngine

    with pytest.raises(SynthtrajError, match="cannot start"):
        generate_dataset(tmp_path / "o", 20, SMALL, default_chain(), shard_size=10, engine=unreachable)
    assert not (tmp_path / "o").exists()
