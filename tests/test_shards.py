"""MCAP shards: round trip, random access, plain-mcap decoding, manifest checks, corruption fuzzing."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from synthtraj.errors import ShardError
from synthtraj.reports.inspection import check_dir, inspect_dir
from synthtraj.store.files import temp_name
from synthtraj.store.sample import Sample
from synthtraj.store.shards import MANIFEST, ShardReader, ShardWriter, shard_name


def make_sample(i: int, n_futures: int | None = None) -> Sample:
    """A hand-made sample: a road stripe, a straight past, 1..5 futures fanning out."""
    rng = np.random.default_rng(i)
    m = np.zeros((360, 360), np.uint8)
    m[:, 160:200] = 2
    m[:, 166:194] = 1
    m[rng.random((360, 360)) < 0.02] = 0
    past = np.stack([np.zeros(20), np.linspace(-19, 0, 20)], 1).astype(np.float32)
    f = n_futures or 1 + i % 5
    t = np.arange(1, 41)[None, :]
    ang = np.linspace(-0.4, 0.4, f)[:, None]
    futures = np.stack([np.sin(ang) * t, np.cos(ang) * t], -1).astype(np.float32)
    return Sample(i, "synthetic", m, past, futures, {"k": str(i)})


def write(tmp_path, n=25, shard_size=10, metadata=None):
    d = tmp_path / "ds"
    d.mkdir(parents=True)
    with ShardWriter(d, shard_size=shard_size, metadata=metadata or {"seed": 1}) as w:
        for i in range(n):
            w.write(make_sample(i))
    return d


def test_round_trip_and_random_access(tmp_path):
    d = write(tmp_path)
    assert sorted(p.name for p in d.iterdir()) == [MANIFEST] + [shard_name(i) for i in range(3)]
    r = ShardReader(d)
    assert len(r) == 25
    assert r.manifest["count"] == 25 and [e["count"] for e in r.manifest["shards"]] == [10, 10, 5]
    for i in [24, 0, 13, 7, 13, -1]:
        s, ref = r[i], make_sample(i % 25)
        assert s.index == ref.index and s.source == "synthetic" and s.tags == ref.tags
        np.testing.assert_array_equal(s.map, ref.map)
        np.testing.assert_array_equal(s.past, ref.past)
        np.testing.assert_array_equal(s.futures, ref.futures)
        assert s.map.dtype == np.uint8 and s.past.dtype == np.float32 and s.futures.shape[1:] == (40, 2)
    assert [s.index for s in r] == list(range(25))
    with pytest.raises(IndexError):
        r[25]


def test_deterministic_bytes(tmp_path):
    a, b = write(tmp_path / "a"), write(tmp_path / "b")
    for name in [MANIFEST] + [shard_name(i) for i in range(3)]:
        assert (a / name).read_bytes() == (b / name).read_bytes()


def test_plain_mcap_reader_decodes_without_synthtraj(tmp_path):
    d = write(tmp_path, n=12)
    code = f"""
import sys, numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
with open({str(d / shard_name(0))!r}, "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    out = []
    for schema, channel, message, msg in r.iter_decoded_messages(topics=["/sample"]):
        b = np.frombuffer(msg.map, np.uint8)
        if msg.map_bits == 2:  # four labels a byte, the first pixel in the highest two bits
            b = np.stack([(b >> s) & 3 for s in (6, 4, 2, 0)], axis=1)
        m = b.reshape(msg.height, msg.width)
        out.append((msg.index, schema.name, len(msg.futures), len(msg.past.xy), int(m.sum()), msg.tags["k"],
                    msg.map_bits))
    meta = [x.metadata for x in r.iter_metadata()]
assert not any(k.startswith("synthtraj") for k in sys.modules), "synthtraj was imported"
print(out)
print(meta[0]["schema_version"])
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = eval(res.stdout.splitlines()[0])
    assert [o[0] for o in out] == list(range(10))
    assert all(o[1] == "synthtraj.Sample" and o[3] == 40 for o in out)
    assert [o[2] for o in out] == [1 + i % 5 for i in range(10)]
    assert out[3][4] == int(make_sample(3).map.astype(np.int64).sum()) and out[3][5] == "3"
    assert all(o[6] == 2 for o in out) and res.stdout.splitlines()[1] == "2"


def test_size_per_sample_small(tmp_path):
    d = write(tmp_path, n=40, shard_size=40)
    assert json.loads((d / MANIFEST).read_text())["bytes"] / 40 < 4000


def test_check_and_inspect(tmp_path):
    d = write(tmp_path)
    assert check_dir(d) == []
    info = inspect_dir(d)
    assert info["samples"] == 25 and info["futures_per_sample"] == {str(k): 5 for k in range(1, 6)}
    assert info["map_share"]["road"] > 0.05 and info["metadata"] == {"seed": 1}
    # a stray temp file and a missing manifest are both reported
    temp_name(d / shard_name(3)).write_bytes(b"x")
    assert any("not listed" in p for p in check_dir(d))
    os.remove(d / MANIFEST)
    problems = check_dir(d)
    assert len(problems) == 1 and "manifest.json" in problems[0]
    with pytest.raises(ShardError, match="manifest.json"):
        ShardReader(d)


def test_other_schema_version_refused(tmp_path):
    d = write(tmp_path)
    m = json.loads((d / MANIFEST).read_text())
    m["schema_version"] = 99
    (d / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(ShardError, match="schema version 99"):
        ShardReader(d)


def test_reader_survives_pickle_and_fork(tmp_path):
    d = write(tmp_path)
    r = ShardReader(d)
    assert r[3].index == 3  # opens a handle in this process
    r2 = pickle.loads(pickle.dumps(r))
    assert r2[14].index == 14
    pid = os.fork()
    if pid == 0:  # child: must reopen, not share the parent's handle
        ok = r[21].index == 21 and r._pid == os.getpid()
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert status == 0
    assert r[4].index == 4


def read_all(d, verify=True):
    r = ShardReader(d, verify=verify)
    return [(s.index, s.map.tobytes(), s.past.tobytes(), s.futures.tobytes(), s.tags) for s in r]


@pytest.mark.slow
def test_fuzz_truncation_and_bit_flips(tmp_path):
    """Every mutation of a shard gives ShardError (or, unverified, either ShardError or the exact data)."""
    d = write(tmp_path, n=20, shard_size=20)
    path = d / shard_name(0)
    good = path.read_bytes()
    reference = read_all(d)
    rng = np.random.default_rng(0)
    cuts = sorted(set(rng.integers(1, len(good), 40).tolist()) | {8, len(good) - 1})
    flips = rng.integers(0, len(good) * 8, 150)
    mutations = [good[:c] for c in cuts]
    for bit in flips:
        b = bytearray(good)
        b[bit // 8] ^= 1 << (bit % 8)
        mutations.append(bytes(b))
    silent_unverified = 0
    for data in mutations:
        path.write_bytes(data)
        with pytest.raises(ShardError, match=str(path.name)):
            read_all(d)
        try:  # without the sha256 check: an error naming the file, or data identical to the original
            got = read_all(d, verify=False)
        except ShardError as e:
            assert path.name in str(e)
        else:
            silent_unverified += got != reference
        assert check_dir(d), "check_dir accepted a mutated shard"
    path.write_bytes(good)
    assert read_all(d) == reference and check_dir(d) == []
    # unverified reads can only be fooled by flips inside compressed payload bytes; count, don't hide
    assert silent_unverified < len(flips)


def test_fast_encode_matches_protobuf_runtime_and_decodes_back():
    """The hand-written wire format equals the protobuf runtime's deterministic bytes and decodes (from bytes
    or a view of them) to the sample written."""
    from synthtraj.store.codec import _decode_upb, _encode_upb, decode, encode

    for i in range(12):
        s = make_sample(i)
        s.index = i * 977  # multi-byte varints
        s.tags.update({"video": "drive ü", "a": "1", "zz": "x" * 200})
        data = encode(s)
        assert data == _encode_upb(s)
        for parsed in (decode(data), decode(memoryview(data))):
            assert parsed.index == s.index and parsed.tags == s.tags and parsed.source == s.source
            np.testing.assert_array_equal(parsed.map, s.map)
            np.testing.assert_array_equal(parsed.past, s.past)
            np.testing.assert_array_equal(parsed.futures, s.futures)
        ref = _decode_upb(data)
        assert ref[0] == s.index and ref[7] == s.tags
    odd = make_sample(3)
    odd.tags = {"empty": ""}  # the runtime path: proto3 leaves defaults out
    assert decode(encode(odd)).tags == {"empty": ""} and encode(odd) == _encode_upb(odd)


def test_maps_pack_four_labels_a_byte_and_version_1_messages_still_read():
    """Schema 2 packs maps of labels 0..3 into 2 bits a pixel (a quarter of the bytes); a map with a label >=
    4 (or a pixel count not a multiple of 4) stays one byte a pixel; a version 1 message (no map_bits, one
    byte a pixel) decodes to the same sample; a map_bits this synthtraj does not know is a ShardError."""
    from synthtraj.store.codec import SampleProto, decode, encode, pack_map, unpack_map

    s = make_sample(4)
    s.map[0, :4] = [3, 0, 1, 2]  # every label at every position in a byte
    packed, bits = pack_map(s.map)
    assert bits == 2 and packed.size == s.map.size // 4 and packed[0] == 3 << 6 | 0 << 4 | 1 << 2 | 2
    bits = np.unpackbits(s.map.reshape(-1, 1), axis=1)[:, 6:]  # (pixels, 2): each label's two low bits
    np.testing.assert_array_equal(packed, np.packbits(bits))  # np.packbits' order: the first pixel highest
    data = encode(s)
    np.testing.assert_array_equal(decode(data).map, s.map)
    assert len(data) < s.map.size // 4 + 2000  # the map, then 5 x 40 + 20 points of 8 bytes
    v1 = SampleProto.FromString(data)
    v1.map, v1.map_bits = s.map.tobytes(), 0  # what synthtraj 0.5.0 and older wrote
    old = decode(v1.SerializeToString(deterministic=True))
    np.testing.assert_array_equal(old.map, s.map)
    np.testing.assert_array_equal(old.futures, s.futures)
    wide = make_sample(5)
    wide.map[7, 9] = 200  # not a label: kept as it is
    assert pack_map(wide.map)[1] == 0 and decode(encode(wide)).map[7, 9] == 200
    odd = make_sample(6)
    odd.map = np.ascontiguousarray(odd.map[:359, :359])  # 359 x 359 pixels: not a whole number of bytes
    assert pack_map(odd.map)[1] == 0
    np.testing.assert_array_equal(decode(encode(odd)).map, odd.map)
    tiny = np.random.default_rng(1).integers(0, 4, (2, 6)).astype(np.uint8)  # 3 bytes: looked up byte-wise
    packed, bits = pack_map(tiny)
    assert bits == 2 and packed.size == 3
    np.testing.assert_array_equal(unpack_map(packed.tobytes(), 2, 2, 6, "x"), tiny)
    bad = SampleProto.FromString(data)
    bad.map_bits = 4
    with pytest.raises(ShardError, match="map_bits 4"):
        decode(bad.SerializeToString(), where="x.mcap")
    bad.map_bits = 0  # packed bytes read as one a pixel: the size says so
    with pytest.raises(ShardError, match="map holds 32400 bytes at 8 bits"):
        decode(bad.SerializeToString(), where="x.mcap")


def test_a_schema_1_set_still_reads_and_checks(tmp_path, monkeypatch):
    """Sets written before schema 2 (maps one byte a pixel, version 1 in the manifest and every channel) open,
    decode to the same samples and pass `inspect --check` (--resume refuses to add schema 2 shards to such a
    set: tests/test_integrity.py)."""
    from synthtraj.store import codec, shards

    monkeypatch.setattr(codec, "pack_map", lambda m: (m, 0))  # what synthtraj 0.5.0 and older wrote
    monkeypatch.setattr(shards, "SCHEMA_VERSION", 1)
    d = write(tmp_path, n=12, shard_size=5)
    monkeypatch.undo()
    m = json.loads((d / MANIFEST).read_text())
    assert m["schema_version"] == 1
    r = ShardReader(d)
    assert len(r) == 12 and check_dir(d) == []
    for i in (0, 6, 11):
        np.testing.assert_array_equal(r[i].map, make_sample(i).map)
        np.testing.assert_array_equal(r[i].futures, make_sample(i).futures)
    from mcap.reader import make_reader

    from synthtraj.store.codec import SampleProto

    with open(d / shard_name(0), "rb") as f:
        msg = SampleProto.FromString(next(make_reader(f).iter_messages())[2].data)
    assert len(msg.map) == 360 * 360 and msg.map_bits == 0  # one byte a pixel, as written then
