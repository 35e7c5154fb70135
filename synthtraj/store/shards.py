"""MCAP shards: one directory per dataset, `shard-NNNNNN.mcap` files plus `manifest.json`.

Each shard holds one `/sample` topic whose messages are protobuf `synthtraj.Sample` records; the schema is
registered in the file as a serialized FileDescriptorSet, so any MCAP reader with a protobuf decoder reads it
without this package. Chunks are zstd-compressed (~1 MiB uncompressed, 8 maps). A message's log time is the
sample's index in the dataset, so the chunk index of the file gives random access by index.

Writes are atomic (files.atomic_write) and deterministic: the same samples give the same bytes, so a
resumed run matches an uninterrupted one; each shard's sha256 is taken from the bytes as they are written.
Every zstd frame carries a content checksum, which any MCAP reader checks as it decompresses a chunk. By
default the reader also checks each shard's size and sha256 against the manifest the first time a process
opens it (`verify=False` skips the sha256), and raises ShardError naming the file on any mismatch or decode
failure. The message codec is synthtraj.store.codec; the output folder rules (lock, plan)
synthtraj.store.outdir.
"""

from __future__ import annotations

import bisect
import collections
import hashlib
import json
import os
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Schema

from synthtraj import __version__
from synthtraj.errors import ShardError
from synthtraj.store.codec import (
    READ_VERSIONS,
    SCHEMA_DATA,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    check_message,
    check_sample,
    decode,
    encode_parts,
)
from synthtraj.store.files import atomic_write, write_atomic
from synthtraj.store.mcap_writer import McapWriter
from synthtraj.store.outdir import MANIFEST, PLAN, valid_entry
from synthtraj.store.sample import Sample

TOPIC = "/sample"
FORMAT = "synthtraj-shards"
CHUNK_SIZE = 1 << 20  # bytes of uncompressed records per chunk
_OPEN_LIMIT = 64  # shards a reader keeps open per process
# decoded chunks a reader keeps (~1 MiB each): a shuffle inside a few chunks decodes each once
CACHE_CHUNKS = 8


def shard_name(i: int) -> str:
    """File name of shard i: shard-000000.mcap."""
    return f"shard-{i:06d}.mcap"


# ------------------------------------------------------------------------------------------------- writing
def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _Hashing:
    """A write-only stream that hashes (sha256) what passes through it and knows its position."""

    def __init__(self, f) -> None:
        self.f, self.sha256, self.pos = f, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.sha256.update(data)
        self.pos += len(data)
        return self.f.write(data)

    def tell(self) -> int:
        return self.pos


def write_shard(directory: str | os.PathLike, shard: int, samples: Iterable[Sample], metadata: dict) -> dict:
    """Write one shard atomically (files.atomic_write). Returns its manifest entry
    {file, first_index, count, bytes, sha256}. `metadata` (JSON-able) goes into the file's metadata record.
    A sample that `codec.check_sample` refuses (non-finite or far-off coordinates, a map not 360 x 360 of
    labels 0..3) is a ShardError naming it, and nothing is written."""
    directory = Path(directory)
    final = directory / shard_name(shard)
    first, count = None, 0
    with atomic_write(final) as raw:
        f = _Hashing(raw)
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
            check_sample(s, f"{final}: sample {s.index}")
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
            "bytes": f.pos, "sha256": f.sha256.hexdigest()}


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
        interrupted = (Path(directory) / PLAN).exists()
        hint = " (an interrupted `generate`: rerun it with --resume)" if interrupted else ""
        raise ShardError(f"{path}: missing, the directory is not a complete shard set{hint}")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ShardError(f"{path}: corrupt manifest ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ShardError(f"{path}: not a synthtraj manifest (format "
                         f"{m.get('format') if isinstance(m, dict) else m!r})")
    if m.get("schema_version") not in READ_VERSIONS:
        raise ShardError(f"{path}: schema version {m.get('schema_version')}; this synthtraj reads "
                         f"versions {', '.join(map(str, READ_VERSIONS))}")
    shards = m.get("shards")
    if not (isinstance(shards, list) and isinstance(m.get("metadata"), dict) and _is_count(m.get("count"))
            and _is_count(m.get("bytes"))):
        raise ShardError(f"{path}: corrupt manifest (needs shards [...], metadata {{...}}, integer count and "
                         "bytes)")
    first = 0
    for e in shards:
        if not (isinstance(e, dict) and valid_entry(e)) or e["first_index"] != first:
            name = e.get("file") if isinstance(e, dict) else e
            raise ShardError(f"{path}: inconsistent shard entry {name!r} (needs file, integer first_index "
                             f"{first}, count, bytes and a sha256)")
        if e["count"] > e["bytes"]:  # a sample takes more than a byte: bounds what a reader allocates
            raise ShardError(f"{path}: shard entry {e['file']!r} claims {e['count']} samples in {e['bytes']} "
                             "bytes (corrupt manifest)")
        first += e["count"]
    if first != m["count"]:
        raise ShardError(f"{path}: count {m['count']} differs from the shards' sum {first}")
    return m


def _is_count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def check_size(path: Path, entry: dict) -> None:
    """ShardError unless shard file `path` exists (a link only inside its folder) with the manifest's size."""
    size = path.stat().st_size if path.is_file() else -1
    if size < 0:
        raise ShardError(f"{path}: shard file missing")
    if path.is_symlink() and not path.resolve().is_relative_to(path.parent.resolve()):
        raise ShardError(f"{path}: a link to {path.resolve()}, outside the shard directory (refused)")
    if size != entry["bytes"]:
        raise ShardError(f"{path}: {size} bytes, the manifest says {entry['bytes']} (truncated or changed)")


class _OpenShard:
    """One open shard file: mcap reader and chunk start times. Decoded chunks go into `cache`, an LRU of
    (path, chunk) -> payloads shared by a reader's open shards (CACHE_CHUNKS entries)."""

    def __init__(self, path: Path, entry: dict, verify: bool,
                 cache: collections.OrderedDict | None = None) -> None:
        self.path = path
        check_size(path, entry)
        if verify and sha256_file(path) != entry["sha256"]:
            raise ShardError(f"{path}: sha256 differs from the manifest (corrupt or changed file)")
        self.file = open(path, "rb")  # noqa: SIM115 (kept open for random access; closed by close())
        try:
            self.reader = make_reader(self.file)
            summary = self.reader.get_summary()
            if summary is None:
                raise ShardError(f"{path}: no summary section (not a finished shard)")
            schemas = [s for s in summary.schemas.values()
                       if s.name == SCHEMA_NAME and s.encoding == "protobuf"]
            channels = [c for c in summary.channels.values() if c.topic == TOPIC]
            if len(schemas) != 1 or len(channels) != 1 or channels[0].schema_id != schemas[0].id:
                raise ShardError(f"{path}: no {TOPIC} channel with the {SCHEMA_NAME} protobuf schema")
            version = channels[0].metadata.get("schema_version")
            if version not in map(str, READ_VERSIONS):
                raise ShardError(f"{path}: schema version {version}; this synthtraj reads versions "
                                 f"{', '.join(map(str, READ_VERSIONS))}")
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
        self.cache = collections.OrderedDict() if cache is None else cache
        self._zstd = zstandard.ZstdDecompressor()  # one context per open shard, reused for every chunk

    def chunk_messages(self, k: int, keep: bool = True) -> list[memoryview]:
        """Raw message payloads of chunk k (indices chunks[k].start .. end), cached (unless not `keep`):
        `_chunk_records` then `_chunk_payloads`; ShardError naming the file when it is malformed."""
        out = self.cache.get((self.path, k))
        if out is not None:
            self.cache.move_to_end((self.path, k))
            return out
        try:
            out = self._chunk_payloads(k, self._chunk_records(k))
        except ShardError:
            raise
        except _READ_ERRORS as e:
            raise ShardError(f"{self.path}: corrupt shard ({type(e).__name__}: {e})") from None
        if not keep:
            return out
        self.cache[(self.path, k)] = out
        if len(self.cache) > CACHE_CHUNKS:
            self.cache.popitem(last=False)
        return out

    def _chunk_records(self, k: int) -> bytes:
        """The uncompressed records of chunk k: reads the chunk record the summary's chunk index points at
        (checked against the index) and decompresses it with this shard's zstd context."""
        c = self.chunks[k]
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
        return raw

    def _chunk_payloads(self, k: int, raw: bytes) -> list[memoryview]:
        """Views of the sample payloads among chunk k's records (MCAP layout: opcode u8, length u64, body): no
        per-record objects, no copies; their log times must run on from the chunk index's start, one by
        one."""
        c = self.chunks[k]
        view = memoryview(raw)
        out = []
        expect = c.message_start_time
        pos, size = 0, len(raw)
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
        return out

    def check_values(self) -> int:
        """`codec.check_message` of every message, chunk by chunk (decoded chunks are not cached); returns
        the messages checked. ShardError naming the file and the sample."""
        seen, where = 0, f"{self.path}: sample "
        for k, c in enumerate(self.chunks):
            for j, data in enumerate(self.chunk_messages(k, keep=False)):
                index = c.message_start_time + j
                if check_message(data, where + str(index)) != index:
                    raise ShardError(f"{self.path}: sample {index} carries another index")
            seen += c.message_end_time + 1 - c.message_start_time
        if seen != self.count or (self.chunks and self.chunks[0].message_start_time != self.first):
            raise ShardError(f"{self.path}: its chunks hold {seen} samples, the manifest says {self.count}")
        return seen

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
                    check_size(d / e["file"], e)  # a stat each: the counts, bounded by the sizes, are real
                    self._shards.append((d / e["file"], e, offset))
                    offset += e["count"]
        self._offsets = [s[2] for s in self._shards]
        self._len = offset
        self._pid = os.getpid()
        self._open: collections.OrderedDict[int, _OpenShard] = collections.OrderedDict()
        self._cache: collections.OrderedDict = collections.OrderedDict()

    def __len__(self) -> int:
        return self._len

    def _shard(self, k: int) -> _OpenShard:
        if self._pid != os.getpid():  # forked: never share the parent's file handles
            self._open, self._cache = collections.OrderedDict(), collections.OrderedDict()
            self._pid = os.getpid()
        s = self._open.get(k)
        if s is None:
            path, entry, _ = self._shards[k]
            s = _OpenShard(path, entry, self.verify, self._cache)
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

    def chunk_starts(self) -> list[int]:
        """Reader positions where each chunk begins, in order (opens every shard once; for ChunkShuffle)."""
        out = []
        for k, (_, _, offset) in enumerate(self._shards):
            s = self._shard(k)
            out += [offset + start - s.first for start in s.starts]
        return out

    def __iter__(self) -> Iterator[Sample]:
        for i in range(self._len):
            yield self[i]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"], state["_cache"] = collections.OrderedDict(), collections.OrderedDict()
        return state

    def close(self) -> None:
        for s in self._open.values():
            s.close()
        self._open.clear()
        self._cache.clear()


def verify_dirs(dirs: Sequence[str | os.PathLike], option: str = "--shards") -> int:
    """Check shard directories before a run reads them: manifest, every shard's size, sha256, summary and
    message count, and every sample's values (`codec.check_message`: finite, in range, a 360 x 360 map of
    labels 0..3). Returns the samples checked; ShardError naming the option, the file and the sample."""
    n = 0
    for d in dirs:
        try:
            reader = ShardReader(d)
            for k in range(len(reader._shards)):
                n += reader._shard(k).check_values()
            reader.close()
        except ShardError as e:
            raise ShardError(f"{option}: {e}") from None
    return n


def shard_metadata(path: str | os.PathLike) -> dict | None:
    """The generator metadata recorded in a shard file, or None if it cannot be read."""
    try:
        with open(path, "rb") as f:
            meta = [m for m in make_reader(f).iter_metadata() if m.name == "synthtraj"]
            return json.loads(meta[0].metadata["metadata"]) if len(meta) == 1 else None
    except (*_READ_ERRORS, ShardError):
        return None


def kept_entry(directory: Path, entry: dict) -> dict | None:
    """`entry` (a journal or manifest entry) if its shard is on disk with exactly the size and sha256 it
    records, else None (--resume rewrites that shard)."""
    path = directory / entry["file"]
    try:
        if not path.is_file() or path.is_symlink() or path.stat().st_size != entry["bytes"]:
            return None
        return entry if sha256_file(path) == entry["sha256"] else None
    except OSError:
        return None
