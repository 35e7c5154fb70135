"""MCAP shards: one directory per dataset, `shard-NNNNNN.mcap` files plus `manifest.json`.

Each shard holds one `/sample` topic whose messages are protobuf `synthtraj.Sample` records; the schema is
registered in the file as a serialized FileDescriptorSet, so any MCAP reader with a protobuf decoder reads it
without this package. Chunks are zstd-compressed (~1 MiB uncompressed, 8 maps). A message's log time is the
sample's index in the dataset, so the chunk index of the file gives random access by index.

Writes are atomic (files.atomic_write) and deterministic: the same samples give the same bytes, so a
resumed run matches an uninterrupted one. The reader checks each shard's size and sha256 against the manifest
the first time a process opens it, and raises ShardError naming the file on any mismatch or decode failure.
"""

from __future__ import annotations

import bisect
import collections
import functools
import hashlib
import json
import os
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import zstandard
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Schema

from synthtraj import __version__
from synthtraj.errors import ShardError
from synthtraj.files import TMP_SUFFIX, atomic_write, write_atomic
from synthtraj.geometry import FUTURE_LEN, MAP_RES, PAST_LEN
from synthtraj.mcap_writer import McapWriter
from synthtraj.samples import Sample

SCHEMA_VERSION = 1  # bump when the message layout changes; readers refuse other versions
SCHEMA_NAME = "synthtraj.Sample"
TOPIC = "/sample"
MANIFEST = "manifest.json"
PLAN = ".plan.json"  # written first by `generate`, removed when the manifest is written
FORMAT = "synthtraj-shards"
CHUNK_SIZE = 1 << 20  # bytes of uncompressed records per chunk
_OPEN_LIMIT = 64  # shards a reader keeps open per process


def shard_name(i: int) -> str:
    """File name of shard i: shard-000000.mcap."""
    return f"shard-{i:06d}.mcap"


# ------------------------------------------------------------------------------------------------- schema
def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The protobuf schema, built in code (no protoc step)."""
    f = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="synthtraj/sample.proto", package="synthtraj", syntax="proto3")
    traj = fdp.message_type.add(name="Trajectory")  # points as x0, y0, x1, y1, ... (metres, canonical frame)
    traj.field.add(name="xy", number=1, type=f.TYPE_FLOAT, label=f.LABEL_REPEATED)
    msg = fdp.message_type.add(name="Sample")
    entry = msg.nested_type.add(name="TagsEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=f.TYPE_STRING, label=f.LABEL_OPTIONAL)
    entry.field.add(name="value", number=2, type=f.TYPE_STRING, label=f.LABEL_OPTIONAL)
    fields = [
        ("index", 1, f.TYPE_UINT64, f.LABEL_OPTIONAL, None),  # sample index in the dataset (= log time)
        ("source", 2, f.TYPE_STRING, f.LABEL_OPTIONAL, None),  # "synthetic" | "kitti"
        ("height", 3, f.TYPE_UINT32, f.LABEL_OPTIONAL, None),  # map rows (360)
        ("width", 4, f.TYPE_UINT32, f.LABEL_OPTIONAL, None),  # map columns (360)
        ("resolution", 5, f.TYPE_FLOAT, f.LABEL_OPTIONAL, None),  # metres per pixel (0.5)
        ("map", 6, f.TYPE_BYTES, f.LABEL_OPTIONAL, None),  # row-major uint8 labels 0 bg, 1 road, 2 sidewalk
        ("past", 7, f.TYPE_MESSAGE, f.LABEL_OPTIONAL, ".synthtraj.Trajectory"),  # 20 points
        ("futures", 8, f.TYPE_MESSAGE, f.LABEL_REPEATED, ".synthtraj.Trajectory"),  # 1..5 x 40 points
        ("tags", 9, f.TYPE_MESSAGE, f.LABEL_REPEATED, ".synthtraj.Sample.TagsEntry"),
    ]
    for name, number, typ, label, type_name in fields:
        fd = msg.field.add(name=name, number=number, type=typ, label=label)
        if type_name:
            fd.type_name = type_name
    return fdp


_FDP = _file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_FDP)
SampleProto = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(SCHEMA_NAME))
SCHEMA_DATA = descriptor_pb2.FileDescriptorSet(file=[_FDP]).SerializeToString()


def _varint(v: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    if v < len(_SMALL_VARINTS):
        return _SMALL_VARINTS[v]
    return _make_varint(v)


def _make_varint(v: int) -> bytes:
    out = bytearray()
    while v > 0x7F:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


_SMALL_VARINTS = [_make_varint(v) for v in range(1 << 14)]  # every length below 16 KiB: one lookup
_RESOLUTION = b"\x2d" + struct.pack("<f", MAP_RES)  # field 5, fixed32


def _encode_upb(sample: Sample) -> bytes:
    """Serialize through the protobuf runtime (the reference the fast path must equal byte for byte)."""
    m = np.ascontiguousarray(sample.map, dtype=np.uint8)
    msg = SampleProto(index=int(sample.index), source=sample.source, height=m.shape[0], width=m.shape[1],
                      resolution=MAP_RES, map=m.tobytes(), tags=dict(sample.tags))
    msg.past.xy.extend(np.asarray(sample.past, dtype=np.float32).ravel().tolist())
    for fut in np.asarray(sample.futures, dtype=np.float32):
        msg.futures.add().xy.extend(fut.ravel().tolist())
    return msg.SerializeToString(deterministic=True)


def encode(sample: Sample) -> bytes:
    """Serialize a Sample (deterministic bytes, equal to the protobuf runtime's deterministic output)."""
    return b"".join(encode_parts(sample)[0])


def encode_parts(sample: Sample) -> tuple[list, int]:
    """The bytes of `encode(sample)` as a list of buffers (the map array itself among them, not copied) and
    their total length.

    Writes the wire format directly: field order, packed little-endian float32 trajectories, map entries
    sorted by key. Unusual samples (empty strings, empty arrays) go through the protobuf runtime instead."""
    m = np.ascontiguousarray(sample.map, dtype=np.uint8)
    past = np.ascontiguousarray(sample.past, dtype="<f4")
    futures = np.ascontiguousarray(sample.futures, dtype="<f4")
    tags = sorted((k.encode(), v.encode()) for k, v in sample.tags.items())
    if m.ndim != 2 or m.size == 0 or past.size == 0 or futures.ndim < 2 or futures[0].size == 0 or not all(
            k and v for k, v in tags) or not sample.source:
        data = _encode_upb(sample)
        return [data], len(data)
    index = int(sample.index)
    head = (b"\x08" + _varint(index) if index else b"") + _map_head(sample.source, m.shape[0], m.shape[1])
    tail = [_traj_head(b"\x3a", past.size), past.tobytes()]
    fut_head = _traj_head(b"\x42", futures[0].size)
    for f in futures:
        tail += [fut_head, f.tobytes()]
    tail += [_tag_entry(k, v) for k, v in tags]
    tail = b"".join(tail)
    return [head, m, tail], len(head) + m.size + len(tail)


@functools.lru_cache(maxsize=64)
def _map_head(source: str, h: int, w: int) -> bytes:
    """Fields 2-5 and the key and length of field 6 (the map) of a Sample message."""
    src = source.encode()
    return b"".join([b"\x12", _varint(len(src)), src, b"\x18", _varint(h), b"\x20", _varint(w), _RESOLUTION,
                     b"\x32", _varint(h * w)])


@functools.lru_cache(maxsize=64)
def _traj_head(tag: bytes, floats: int) -> bytes:
    """Key and lengths before the packed floats of a Trajectory field (past 0x3a, futures 0x42)."""
    inner = b"\x0a" + _varint(4 * floats)
    return tag + _varint(len(inner) + 4 * floats) + inner


@functools.lru_cache(maxsize=4096)
def _tag_entry(k: bytes, v: bytes) -> bytes:
    """One map<string, string> entry of field 9."""
    entry = b"\x0a" + _varint(len(k)) + k + b"\x12" + _varint(len(v)) + v
    return b"\x4a" + _varint(len(entry)) + entry


def _read_varint(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    """(value, next position) of the varint at pos; ValueError when truncated or longer than 10 bytes."""
    value, shift = 0, 0
    while True:
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _decode_fast(data: bytes | memoryview) -> tuple | None:
    """Parse the layout `encode` writes (fields in order, packed trajectories); None for any other layout,
    which the protobuf runtime then parses. Returns (index, source, h, w, map view, past view, future views,
    tags)."""
    pos, end = 0, len(data)
    index, source, h, w, m, past, futures, tags = 0, "", 0, 0, b"", None, [], {}
    last = 0
    while pos < end:
        key = data[pos]  # every key of this schema is one byte
        if key > 0x7F:
            return None
        pos += 1
        field, wire = key >> 3, key & 7
        if field < last or (field == last and field not in (8, 9)):
            return None  # out of order or repeated: let the runtime apply protobuf's merge rules
        last = field
        if wire == 0 and field in (1, 3, 4):
            v, pos = _read_varint(data, pos)
            if field == 1:
                index = v
            elif field == 3:
                h = v
            else:
                w = v
        elif wire == 5 and field == 5:
            pos += 4
        elif wire == 2 and field in (2, 6, 7, 8, 9):
            n, pos = _read_varint(data, pos)
            stop = pos + n
            if stop > end:
                raise ValueError("length beyond the message")
            if field == 2:
                source = str(data[pos:stop], "utf-8")
            elif field == 6:
                m = data[pos:stop] if isinstance(data, memoryview) else memoryview(data)[pos:stop]
            elif field in (7, 8):
                if n == 0:
                    return None
                if data[pos] != 0x0A:
                    return None
                k, p = _read_varint(data, pos + 1)
                if p + k != stop or k % 4:
                    return None
                view = np.frombuffer(data, dtype="<f4", count=k // 4, offset=p)
                if field == 7:
                    past = view
                else:
                    futures.append(view)
            else:
                if data[pos] != 0x0A:
                    return None
                k, p = _read_varint(data, pos + 1)
                if p + k > stop or data[p + k] != 0x12:
                    return None
                key_s = str(data[p : p + k], "utf-8")
                k2, p2 = _read_varint(data, p + k + 1)
                if p2 + k2 != stop:
                    return None
                tags[key_s] = str(data[p2:stop], "utf-8")
            pos = stop
        else:
            return None
    if pos != end:
        raise ValueError("field beyond the message")
    return index, source, h, w, m, past, futures, tags


def _decode_upb(data: bytes) -> tuple:
    msg = SampleProto.FromString(data)
    past = np.array(msg.past.xy, dtype=np.float32) if msg.HasField("past") else None
    futures = [np.array(f.xy, dtype=np.float32) for f in msg.futures]
    return msg.index, msg.source, msg.height, msg.width, msg.map, past, futures, dict(msg.tags)


def decode(data: bytes | memoryview, where: str = "message") -> Sample:
    """Parse one message (bytes or a view of them) into a Sample; ShardError naming `where` if it is
    malformed."""
    try:
        fields = _decode_fast(data)
    except (ValueError, IndexError, UnicodeDecodeError):
        fields = None  # malformed for the fast path: the runtime decides (and names the problem)
    if fields is None:
        try:
            fields = _decode_upb(bytes(data))
        except DecodeError as e:
            raise ShardError(f"{where}: corrupt sample message ({e})") from None
    index, source, h, w, m, past, futures, tags = fields
    if len(m) != h * w or h == 0:
        raise ShardError(f"{where}: map holds {len(m)} bytes, expected {h} x {w}")
    n_fut = len(futures)
    if past is None or past.size != 2 * PAST_LEN or not 1 <= n_fut <= 5:
        size = 0 if past is None else past.size
        raise ShardError(f"{where}: bad trajectory sizes (past {size // 2} points, {n_fut} futures)")
    for k, fut in enumerate(futures):
        if fut.size != 2 * FUTURE_LEN:
            raise ShardError(f"{where}: future {k} holds {fut.size // 2} points, expected {FUTURE_LEN}")
    return Sample(
        index=int(index),
        source=source,
        map=np.frombuffer(m, dtype=np.uint8).reshape(h, w).copy(),
        past=past.astype(np.float32).reshape(PAST_LEN, 2),
        futures=np.array(futures, dtype=np.float32).reshape(n_fut, FUTURE_LEN, 2),
        tags=tags,
    )


# ------------------------------------------------------------------------------------------------- writing
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(directory: str | os.PathLike, shard: int, samples: Iterable[Sample], metadata: dict) -> dict:
    """Write one shard atomically (files.atomic_write). Returns its manifest entry
    {file, first_index, count, bytes, sha256}. `metadata` (JSON-able) goes into the file's metadata record."""
    directory = Path(directory)
    final = directory / shard_name(shard)
    first, count = None, 0
    with atomic_write(final) as f:
        schema = Schema(id=1, name=SCHEMA_NAME, encoding="protobuf", data=SCHEMA_DATA)
        channel = Channel(id=1, topic=TOPIC, message_encoding="protobuf", schema_id=1,
                          metadata={"schema_version": str(SCHEMA_VERSION)})
        w = McapWriter(f, schema, channel, library=f"synthtraj/{__version__}", chunk_size=CHUNK_SIZE)
        for s in samples:
            if first is None:
                first = int(s.index)
            elif s.index != first + count:
                raise ShardError(f"{final}: sample indices must be consecutive ({s.index} after "
                                 f"{first + count - 1})")
            w.add(int(s.index), *encode_parts(s))
            count += 1
        w.add_metadata("synthtraj", {
            "format": FORMAT,
            "schema_version": str(SCHEMA_VERSION),
            "synthtraj_version": __version__,
            "shard": str(shard),
            "first_index": str(first if first is not None else 0),
            "count": str(count),
            "metadata": json.dumps(metadata, sort_keys=True),
        })
        w.finish()
    return {"file": final.name, "first_index": first if first is not None else 0, "count": count,
            "bytes": final.stat().st_size, "sha256": _sha256(final)}


def write_json_atomic(path: Path, obj: dict) -> None:
    """Write JSON deterministically (sorted keys), atomically."""
    write_atomic(path, json.dumps(obj, indent=1, sort_keys=True) + "\n")


def make_manifest(entries: list[dict], metadata: dict, shard_size: int) -> dict:
    """The manifest.json content: format, schema version, counts, per-shard entries, generator metadata."""
    entries = sorted(entries, key=lambda e: e["file"])
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "synthtraj_version": __version__,
        "count": sum(e["count"] for e in entries),
        "shard_size": shard_size,
        "bytes": sum(e["bytes"] for e in entries),
        "shards": entries,
        "metadata": metadata,
    }


class ShardWriter:
    """Write samples into shards of `shard_size`, rolling over by count; `close()` writes the manifest.

    with ShardWriter("out/", shard_size=1000, metadata={...}) as w:
        for s in samples: w.write(s)
    `on_shard(entry)` is called after each shard is finished. Sample indices must be 0, 1, 2, ...
    """

    def __init__(self, directory: str | os.PathLike, shard_size: int = 1000, metadata: dict | None = None,
                 on_shard=None) -> None:
        if shard_size < 1:
            raise ShardError(f"--shard-size must be >= 1, got {shard_size}")
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise ShardError(f"{self.directory}: output directory does not exist")
        self.shard_size = shard_size
        self.metadata = dict(metadata or {})
        self.on_shard = on_shard
        self.entries: list[dict] = []
        self._buffer: list[Sample] = []
        self._next = 0
        self.manifest: dict | None = None

    def write(self, sample: Sample) -> None:
        if sample.index != self._next:
            raise ShardError(f"{self.directory}: expected sample index {self._next}, got {sample.index}")
        self._buffer.append(sample)
        self._next += 1
        if len(self._buffer) == self.shard_size:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        entry = write_shard(self.directory, len(self.entries), self._buffer, self.metadata)
        self._buffer = []
        self.entries.append(entry)
        if self.on_shard:
            self.on_shard(entry)

    def close(self) -> dict:
        """Finish the last shard and write manifest.json; returns the manifest."""
        if self.manifest is None:
            self._flush()
            self.manifest = make_manifest(self.entries, self.metadata, self.shard_size)
            write_json_atomic(self.directory / MANIFEST, self.manifest)
        return self.manifest

    def __enter__(self) -> ShardWriter:  # noqa: PYI034
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()  # on error: finished shards stay, no manifest, so the directory reads as incomplete


# ------------------------------------------------------------------------------------------------- reading
_READ_ERRORS = (McapError, struct.error, zstandard.ZstdError, zlib.error, DecodeError, ValueError, KeyError,
                IndexError, EOFError, OSError, UnicodeDecodeError, TypeError, MemoryError, OverflowError)


def load_manifest(directory: str | os.PathLike) -> dict:
    """Read and validate manifest.json; ShardError naming the file when missing, corrupt or of another
    schema version."""
    path = Path(directory) / MANIFEST
    if not Path(directory).is_dir():
        raise ShardError(f"{directory}: no such shard directory")
    if not path.is_file():
        hint = " (an interrupted `generate`: rerun it with --resume)" if (Path(directory) / PLAN).exists() else ""
        raise ShardError(f"{path}: missing, the directory is not a complete shard set{hint}")
    try:
        m = json.loads(path.read_text())
        if m.get("format") != FORMAT:
            raise ShardError(f"{path}: not a synthtraj manifest (format {m.get('format')!r})")
        if m.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(f"{path}: schema version {m.get('schema_version')}; this synthtraj reads "
                             f"version {SCHEMA_VERSION}")
        first = 0
        for e in m["shards"]:
            if not (isinstance(e["file"], str) and e["first_index"] == first and e["count"] >= 0
                    and isinstance(e["sha256"], str) and e["bytes"] > 0) or "/" in e["file"]:
                raise ShardError(f"{path}: inconsistent shard entry {e.get('file')!r}")
            first += e["count"]
        if first != m["count"]:
            raise ShardError(f"{path}: count {m['count']} differs from the shards' sum {first}")
    except ShardError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ShardError(f"{path}: corrupt manifest ({type(e).__name__}: {e})") from None
    return m


class _OpenShard:
    """One open shard file: mcap reader, chunk start times, and the last decoded chunk."""

    def __init__(self, path: Path, entry: dict, verify: bool) -> None:
        self.path = path
        size = path.stat().st_size if path.is_file() else -1
        if size < 0:
            raise ShardError(f"{path}: shard file missing")
        if path.is_symlink() and not path.resolve().is_relative_to(path.parent.resolve()):
            raise ShardError(f"{path}: a link to {path.resolve()}, outside the shard directory (refused)")
        if size != entry["bytes"]:
            raise ShardError(f"{path}: {size} bytes, the manifest says {entry['bytes']} (truncated or changed)")
        if verify and _sha256(path) != entry["sha256"]:
            raise ShardError(f"{path}: sha256 differs from the manifest (corrupt or changed file)")
        self.file = open(path, "rb")  # noqa: SIM115 (kept open for random access; closed by close())
        try:
            self.reader = make_reader(self.file)
            summary = self.reader.get_summary()
            if summary is None:
                raise ShardError(f"{path}: no summary section (not a finished shard)")
            schemas = [s for s in summary.schemas.values() if s.name == SCHEMA_NAME and s.encoding == "protobuf"]
            channels = [c for c in summary.channels.values() if c.topic == TOPIC]
            if len(schemas) != 1 or len(channels) != 1 or channels[0].schema_id != schemas[0].id:
                raise ShardError(f"{path}: no {TOPIC} channel with the {SCHEMA_NAME} protobuf schema")
            version = channels[0].metadata.get("schema_version")
            if version != str(SCHEMA_VERSION):
                raise ShardError(f"{path}: schema version {version}; this synthtraj reads version {SCHEMA_VERSION}")
            self.channel_id = channels[0].id
            self.chunks = sorted(summary.chunk_indexes, key=lambda c: c.message_start_time)
            self.starts = [c.message_start_time for c in self.chunks]
            n = summary.statistics.message_count if summary.statistics else -1
            if n != entry["count"]:
                raise ShardError(f"{path}: {n} messages, the manifest says {entry['count']}")
        except ShardError:
            self.file.close()
            raise
        except _READ_ERRORS as e:
            self.file.close()
            raise ShardError(f"{path}: corrupt shard ({type(e).__name__}: {e})") from None
        self.first = entry["first_index"]
        self.count = entry["count"]
        self.cached: tuple[int, list[memoryview]] | None = None
        self._zstd = zstandard.ZstdDecompressor()  # one context per open shard, reused for every chunk

    def chunk_messages(self, k: int) -> list[memoryview]:
        """Raw message payloads of chunk k (indices chunks[k].start .. end), cached.

        Reads the chunk record the summary's chunk index points at, decompresses it with this shard's zstd
        context and walks its records (MCAP layout: opcode u8, length u64, body), keeping views of the
        message payloads: no per-record objects, no copies."""
        if self.cached is not None and self.cached[0] == k:
            return self.cached[1]
        c = self.chunks[k]
        try:
            self.file.seek(c.chunk_start_offset)
            head = self.file.read(9)
            if len(head) != 9 or head[0] != Opcode.CHUNK:
                raise ShardError(f"{self.path}: chunk index points at no chunk (offset {c.chunk_start_offset})")
            (length,) = struct.unpack_from("<Q", head, 1)
            if length + 9 != c.chunk_length:
                raise ShardError(f"{self.path}: chunk {k} is {length + 9} bytes, its index says {c.chunk_length}")
            body = self.file.read(length)
            if len(body) != length:
                raise ShardError(f"{self.path}: chunk {k} is truncated")
            start, _, size, _, n = struct.unpack_from("<QQQII", body, 0)
            compression = body[32 : 32 + n]
            (n_data,) = struct.unpack_from("<Q", body, 32 + n)
            if start != c.message_start_time or 40 + n + n_data != length:
                raise ShardError(f"{self.path}: chunk {k} header disagrees with its index")
            data = memoryview(body)[40 + n :]
            if compression == b"zstd":
                raw = self._zstd.decompress(data, max_output_size=size)
            elif compression == b"":
                raw = bytes(data)
            else:
                raise ShardError(f"{self.path}: chunk {k} uses unsupported compression {compression!r}")
            if len(raw) != size:
                raise ShardError(f"{self.path}: chunk {k} holds {len(raw)} bytes, its header says {size}")
            view = memoryview(raw)
            out = []
            expect = c.message_start_time
            pos = 0
            while pos < size:
                opcode = raw[pos]
                (n,) = struct.unpack_from("<Q", raw, pos + 1)
                stop = pos + 9 + n
                if stop > size:
                    raise ShardError(f"{self.path}: chunk {k}: record beyond the chunk at byte {pos}")
                if opcode == Opcode.MESSAGE:
                    channel, _, log_time, _ = struct.unpack_from("<HIQQ", raw, pos + 9)
                    if channel == self.channel_id:
                        if log_time != expect:
                            raise ShardError(f"{self.path}: message order broken at index {log_time}")
                        out.append(view[pos + 31 : stop])
                        expect += 1
                pos = stop
            if expect != c.message_end_time + 1:
                raise ShardError(f"{self.path}: chunk {k} holds {len(out)} messages, its index says "
                                 f"{c.message_end_time + 1 - c.message_start_time}")
        except ShardError:
            raise
        except _READ_ERRORS as e:
            raise ShardError(f"{self.path}: corrupt shard ({type(e).__name__}: {e})") from None
        self.cached = (k, out)
        return out

    def get(self, index: int) -> Sample:
        """Sample with dataset index `index` (first <= index < first + count)."""
        k = bisect.bisect_right(self.starts, index) - 1
        if k < 0:
            raise ShardError(f"{self.path}: no chunk holds sample {index}")
        msgs = self.chunk_messages(k)
        j = index - self.chunks[k].message_start_time
        if j >= len(msgs):
            raise ShardError(f"{self.path}: no chunk holds sample {index}")
        s = decode(msgs[j], f"{self.path}: sample {index}")
        if s.index != index:
            raise ShardError(f"{self.path}: sample {index} carries index {s.index}")
        return s

    def close(self) -> None:
        self.file.close()


class ShardReader:
    """Random-access reader over one shard directory or a list of them (concatenated in order).

    len(r), r[i] -> Sample, iteration; `.manifest` (the first directory's), `.manifests`. Files open lazily
    per process (handles are dropped after fork and when pickled), each checked against the manifest (size,
    sha256) on first open; any truncated or corrupt input raises ShardError naming the file.
    """

    def __init__(self, path: str | os.PathLike | Sequence[str | os.PathLike], verify: bool = True) -> None:
        paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
        if not paths:
            raise ShardError("ShardReader needs at least one shard directory")
        self.dirs = [Path(p) for p in paths]
        self.verify = verify
        self.manifests = [load_manifest(d) for d in self.dirs]
        self.manifest = self.manifests[0]
        self._shards: list[tuple[Path, dict, int]] = []  # (file, entry, global offset)
        offset = 0
        for d, m in zip(self.dirs, self.manifests):
            for e in m["shards"]:
                if e["count"]:
                    self._shards.append((d / e["file"], e, offset))
                    offset += e["count"]
        self._offsets = [s[2] for s in self._shards]
        self._len = offset
        self._pid = os.getpid()
        self._open: collections.OrderedDict[int, _OpenShard] = collections.OrderedDict()

    def __len__(self) -> int:
        return self._len

    def _shard(self, k: int) -> _OpenShard:
        if self._pid != os.getpid():  # forked: never share the parent's file handles
            self._open = collections.OrderedDict()
            self._pid = os.getpid()
        s = self._open.get(k)
        if s is None:
            path, entry, _ = self._shards[k]
            s = _OpenShard(path, entry, self.verify)
            self._open[k] = s
            if len(self._open) > _OPEN_LIMIT:
                self._open.popitem(last=False)[1].close()
        else:
            self._open.move_to_end(k)
        return s

    def locate(self, i: int) -> tuple[int, int]:
        """(shard number, dataset index inside that shard's directory) of reader position i."""
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"sample {i} out of range (0..{self._len - 1})")
        k = bisect.bisect_right(self._offsets, i) - 1
        _, entry, offset = self._shards[k]
        return k, entry["first_index"] + i - offset

    def __getitem__(self, i: int) -> Sample:
        k, index = self.locate(int(i))
        return self._shard(k).get(index)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(self._len):
            yield self[i]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = collections.OrderedDict()
        return state

    def close(self) -> None:
        for s in self._open.values():
            s.close()
        self._open.clear()


# ------------------------------------------------------------------------------------------------- checking
def check_dir(path: str | os.PathLike) -> list[str]:
    """Validate a shard directory against its manifest: every shard's size, sha256, schema, metadata, message
    count and that every sample decodes with the right index. Returns the problems found (empty = valid)."""
    path = Path(path)
    try:
        manifest = load_manifest(path)
    except ShardError as e:
        return [str(e)]
    problems = []
    listed = {e["file"] for e in manifest["shards"]}
    for extra in sorted(p for p in path.iterdir() if _ours(p.name) and p.name not in (MANIFEST, PLAN)):
        if extra.name not in listed:
            problems.append(f"{extra}: not listed in the manifest (left over from an interrupted run?)")
    for e in manifest["shards"]:
        f = path / e["file"]
        try:
            s = _OpenShard(f, e, verify=True)
        except ShardError as err:
            problems.append(str(err))
            continue
        try:
            meta = _file_metadata(s)
            if meta.get("schema_version") != str(SCHEMA_VERSION) or meta.get("count") != str(e["count"]):
                problems.append(f"{f}: metadata record disagrees with the manifest")
            elif json.loads(meta.get("metadata", "null")) != manifest["metadata"]:
                problems.append(f"{f}: generator metadata differs from the manifest's")
            for index in range(e["first_index"], e["first_index"] + e["count"]):
                s.get(index)
        except ShardError as err:
            problems.append(str(err))
        except _READ_ERRORS as err:
            problems.append(f"{f}: corrupt shard ({type(err).__name__}: {err})")
        finally:
            s.close()
    return problems


def _file_metadata(s: _OpenShard) -> dict:
    records = [m for m in s.reader.iter_metadata() if m.name == "synthtraj"]
    if len(records) != 1:
        raise ShardError(f"{s.path}: expected one synthtraj metadata record, found {len(records)}")
    return dict(records[0].metadata)


def inspect_dir(path: str | os.PathLike, max_samples: int = 5000) -> dict:
    """Summary of a shard directory: counts, bytes, metadata, futures-per-sample histogram, kinematics
    (over up to `max_samples` evenly spaced samples) and map label shares."""
    reader = ShardReader(path, verify=False)
    n = len(reader)
    m = reader.manifest
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).astype(np.int64)) if n else np.array([], int)
    hist: collections.Counter[int] = collections.Counter()
    sources: collections.Counter[str] = collections.Counter()
    past_speed, fut_speed, fut_len, turn, spread, labels = [], [], [], [], [], np.zeros(3)
    zeroed = 0
    for i in idx:
        s = reader[int(i)]
        hist[len(s.futures)] += 1
        sources[s.source] += 1
        zeroed += s.tags.get("zeroed") == "true"
        past_speed.append(np.linalg.norm(np.diff(s.past, axis=0), axis=1).mean() * 10)
        steps = np.diff(np.concatenate([np.zeros((len(s.futures), 1, 2), np.float32), s.futures], 1), axis=1)
        fut_speed.append(np.linalg.norm(steps, axis=2).mean() * 10)
        fut_len.append(np.linalg.norm(steps, axis=2).sum(1).mean())
        end = s.futures[:, -1]
        turn.append(np.degrees(np.abs(np.arctan2(end[:, 0], np.maximum(end[:, 1], 1e-6)))).mean())
        if len(s.futures) > 1:
            spread.append(np.linalg.norm(end[:, None] - end[None], axis=-1).max())
        labels += np.bincount(s.map.ravel(), minlength=3)[:3]
    reader.close()

    def stats(v: list[float]) -> dict:
        if not v:
            return {}
        a = np.asarray(v, dtype=np.float64)
        return {"mean": round(float(a.mean()), 3), "p5": round(float(np.percentile(a, 5)), 3),
                "p50": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3)}

    total = labels.sum() or 1
    return {
        "path": str(path),
        "samples": n,
        "shards": len(m["shards"]),
        "bytes": m["bytes"],
        "bytes_per_sample": round(m["bytes"] / n, 1) if n else None,
        "inspected": len(idx),
        "sources": dict(sources),
        "futures_per_sample": {str(k): hist[k] for k in sorted(hist)},
        "zeroed": zeroed,
        "past_speed_mps": stats(past_speed),
        "future_speed_mps": stats(fut_speed),
        "future_length_m": stats(fut_len),
        "future_end_bearing_deg": stats(turn),
        "future_endpoint_spread_m": stats(spread),
        "map_share": {"background": round(float(labels[0] / total), 4), "road": round(float(labels[1] / total), 4),
                      "sidewalk": round(float(labels[2] / total), 4)},
        "metadata": m["metadata"],
    }


# ------------------------------------------------------------------------------------------------- output dirs
def _ours(name: str) -> bool:
    """A file this package writes into a shard directory, or the temp name of one."""
    if name.endswith(TMP_SUFFIX) and name.startswith("."):
        name = name[1:].rsplit(".", 3)[0]  # .NAME.PID.RANDOM.tmp -> NAME
    return (name.startswith("shard-") and name.endswith(".mcap")) or name in (MANIFEST, PLAN)


def prepare_output(directory: str | os.PathLike, resume: bool = False, overwrite: bool = False,
                   option: str = "-o/--output") -> Path:
    """Create or clear an output directory. A non-empty one needs `resume` (keep finished shards) or
    `overwrite` (delete this package's files; refuse when others are there). Removes stale *.tmp files.
    SynthtrajError (ShardError) naming the directory otherwise."""
    if resume and overwrite:
        raise ShardError("--resume and --overwrite exclude each other")
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise ShardError(f"{option} {d}: exists and is not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / ".write-test.tmp"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ShardError(f"{option} {d}: cannot write there ({e.strerror or e})") from None
    names = sorted(p.name for p in d.iterdir())
    if names and not (resume or overwrite):
        raise ShardError(f"{option} {d}: directory is not empty; pass --resume to finish an interrupted run "
                         f"or --overwrite to replace it")
    others = [n for n in names if not _ours(n)]
    if others and (resume or overwrite):
        flag = "--overwrite" if overwrite else "--resume"
        raise ShardError(f"{option} {d}: {flag} refuses, it holds files synthtraj did not write "
                         f"({', '.join(others[:3])})")
    if overwrite:
        for n in names:
            (d / n).unlink()
    remove_temps(d)
    return d


def remove_temps(directory: Path) -> None:
    """Delete the temp files of this package's writers in `directory` (left by killed writers; call it only
    while no writer of this directory runs)."""
    for p in directory.iterdir():
        if p.name.endswith(TMP_SUFFIX) and _ours(p.name):
            p.unlink(missing_ok=True)


def shard_metadata(path: str | os.PathLike) -> dict | None:
    """The generator metadata recorded in a shard file, or None if it cannot be read."""
    try:
        with open(path, "rb") as f:
            meta = [m for m in make_reader(f).iter_metadata() if m.name == "synthtraj"]
            return json.loads(meta[0].metadata["metadata"]) if len(meta) == 1 else None
    except (*_READ_ERRORS, ShardError):
        return None


def shard_entry(directory: str | os.PathLike, shard: int, metadata: dict) -> dict | None:
    """Manifest entry of a finished shard already on disk (for --resume), or None if it is missing, corrupt
    or was written with other metadata."""
    path = Path(directory) / shard_name(shard)
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = [m for m in reader.iter_metadata() if m.name == "synthtraj"]
            summary = reader.get_summary()
            if len(meta) != 1 or summary is None or summary.statistics is None:
                return None
            m = meta[0].metadata
            if m.get("schema_version") != str(SCHEMA_VERSION) or json.loads(m["metadata"]) != metadata:
                return None
            count = int(m["count"])
            if summary.statistics.message_count != count:
                return None
            first = int(m["first_index"])
    except (*_READ_ERRORS, ShardError):
        return None
    return {"file": path.name, "first_index": first, "count": count, "bytes": path.stat().st_size,
            "sha256": _sha256(path)}
