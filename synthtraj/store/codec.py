"""The Sample message: its protobuf schema (built in code, no protoc step) and the codec.

`encode_parts` writes the wire format directly (the same bytes as the protobuf runtime's deterministic output,
which `_encode_upb` is kept as the reference for); `decode` parses through the protobuf runtime.
"""

from __future__ import annotations

import functools
import struct

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from synthtraj.errors import ShardError
from synthtraj.geometry import FUTURE_LEN, MAP_RES, MAP_SIZE, PAST_LEN
from synthtraj.store.sample import Sample

SCHEMA_VERSION = 2  # what writers write; bump when the message layout changes
READ_VERSIONS = (1, 2)  # what readers read; 1: the map one byte a pixel, always; 2 adds map_bits (field 10)
SCHEMA_NAME = "synthtraj.Sample"
# map_bits 2: four labels a byte, the first pixel in the highest two bits (the order of np.packbits). Maps
# hold labels 0..2, so a quarter of the bytes, which zstd then stores in about 0.7 of the space
# (data/README.md).
_PACK = np.uint32(1 | 1 << 10 | 1 << 20 | 1 << 30)  # byte k of a word lands in bits 24 + 2(3 - k), no carries
# map labels a shard may hold: 0 background, 1 road, 2 sidewalk, 3 crossing (av2 --crossings label)
LABELS = 4
XY_LIMIT = 1e4  # metres: the largest |x| or |y| of a trajectory point in the canonical frame (the map spans
# 90 m either way; 10 km from the present is no vehicle 6 s away)
MAX_FUTURES = 5

def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The protobuf schema, built in code (no protoc step)."""
    f = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="synthtraj/sample.proto", package="synthtraj",
                                             syntax="proto3")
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
        ("map", 6, f.TYPE_BYTES, f.LABEL_OPTIONAL, None),  # row-major labels 0 bg, 1 road, 2 sidewalk
        ("past", 7, f.TYPE_MESSAGE, f.LABEL_OPTIONAL, ".synthtraj.Trajectory"),  # 20 points
        ("futures", 8, f.TYPE_MESSAGE, f.LABEL_REPEATED, ".synthtraj.Trajectory"),  # 1..5 x 40 points
        ("tags", 9, f.TYPE_MESSAGE, f.LABEL_REPEATED, ".synthtraj.Sample.TagsEntry"),
        ("map_bits", 10, f.TYPE_UINT32, f.LABEL_OPTIONAL, None),  # 0 (absent): a byte a pixel; 2: packed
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


def pack_map(m: np.ndarray) -> tuple[np.ndarray, int]:
    """(map bytes, map_bits) of a uint8 map: four labels a byte (bits 2) when every label is below 4 and the
    pixel count a multiple of 4, else the map itself (bits 0)."""
    if m.size == 0 or m.size % 4 or m.max() >= 4:
        return m, 0
    word = m.reshape(-1).view("<u4") * _PACK  # four pixels a word, the first in the lowest byte
    word >>= 24
    return word.astype(np.uint8), 2


@functools.cache
def _unpack_table(labels: int) -> np.ndarray:
    """The `labels` 2-bit labels (4 or 8) of every byte (4) or little-endian 16-bit word (8), as one word
    each: unpacking is then one gather (8 labels a lookup: 16200 lookups a map, the table 512 KiB)."""
    v = np.arange(1 << (2 * labels), dtype=np.uint32)
    k = np.arange(labels, dtype=np.uint32)
    shift = 8 * (k // 4) + 2 * (3 - k % 4)  # label k: byte k // 4 (little-endian), highest bits first
    return ((v[:, None] >> shift) & 3).astype(np.uint8).view(f"<u{labels}").ravel()


def unpack_map(data, bits: int, h: int, w: int, where: str) -> np.ndarray:
    """The (h, w) uint8 map of a message's map bytes and map_bits; ShardError naming `where` if they do not
    fit."""
    if bits == 0 and len(data) == h * w and h:
        return np.frombuffer(data, dtype=np.uint8).reshape(h, w).copy()
    if bits == 2 and 4 * len(data) == h * w and h:
        word = 2 if len(data) % 2 == 0 else 1  # bytes per lookup
        table = _unpack_table(4 * word)
        return np.take(table, np.frombuffer(data, dtype=f"<u{word}")).view(np.uint8).reshape(h, w)
    if bits not in (0, 2):
        raise ShardError(f"{where}: map_bits {bits} (this synthtraj reads 0 and 2)")
    raise ShardError(f"{where}: map holds {len(data)} bytes at {bits or 8} bits a pixel, expected {h} x {w}")


def _encode_upb(sample: Sample) -> bytes:
    """Serialize through the protobuf runtime (the reference the fast path must equal byte for byte)."""
    m = np.ascontiguousarray(sample.map, dtype=np.uint8)
    packed, bits = pack_map(m)
    msg = SampleProto(index=int(sample.index), source=sample.source, height=m.shape[0], width=m.shape[1],
                      resolution=MAP_RES, map=packed.tobytes(), tags=dict(sample.tags), map_bits=bits)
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
    tags = _tag_entries(tuple(sorted(sample.tags.items())))
    if m.ndim != 2 or m.size == 0 or past.size == 0 or futures.ndim < 2 or futures[0].size == 0 \
            or tags is None or not sample.source:
        data = _encode_upb(sample)
        return [data], len(data)
    index = int(sample.index)
    packed, bits = pack_map(m)
    head = (b"\x08" + _varint(index) if index else b"") + _map_head(sample.source, m.shape[0], m.shape[1],
                                                                     packed.size)
    tail = [_traj_head(b"\x3a", past.size), past.tobytes()]
    fut_head = _traj_head(b"\x42", futures[0].size)
    for f in futures:
        tail += [fut_head, f.tobytes()]
    tail += [tags, b"\x50" + _varint(bits)] if bits else [tags]
    tail = b"".join(tail)
    return [head, packed, tail], len(head) + packed.size + len(tail)


@functools.lru_cache(maxsize=64)
def _map_head(source: str, h: int, w: int, nbytes: int) -> bytes:
    """Fields 2-5 and the key and length (nbytes) of field 6 (the map) of a Sample message."""
    src = source.encode()
    return b"".join([b"\x12", _varint(len(src)), src, b"\x18", _varint(h), b"\x20", _varint(w), _RESOLUTION,
                     b"\x32", _varint(nbytes)])


@functools.lru_cache(maxsize=64)
def _traj_head(tag: bytes, floats: int) -> bytes:
    """Key and lengths before the packed floats of a Trajectory field (past 0x3a, futures 0x42)."""
    inner = b"\x0a" + _varint(4 * floats)
    return tag + _varint(len(inner) + 4 * floats) + inner


@functools.lru_cache(maxsize=4096)
def _tag_entries(items: tuple[tuple[str, str], ...]) -> bytes | None:
    """Field 9 of tags (key, value) sorted by key (a sample's tags repeat: cached); None when a key or a value
    is empty (the protobuf runtime encodes those)."""
    if not all(k and v for k, v in items):
        return None
    return b"".join(_tag_entry(k.encode(), v.encode()) for k, v in items)


def _tag_entry(k: bytes, v: bytes) -> bytes:
    """One map<string, string> entry of field 9."""
    entry = b"\x0a" + _varint(len(k)) + k + b"\x12" + _varint(len(v)) + v
    return b"\x4a" + _varint(len(entry)) + entry


def _decode_upb(data: bytes) -> tuple:
    """The fields `_fields` returns, through the protobuf runtime (DecodeError when malformed)."""
    msg = SampleProto.FromString(data)
    past = np.array(msg.past.xy, dtype=np.float32) if msg.HasField("past") else None
    futures = [np.array(f.xy, dtype=np.float32) for f in msg.futures]
    return msg.index, msg.source, msg.height, msg.width, msg.map, past, futures, dict(msg.tags), msg.map_bits


def _fields(data: bytes | memoryview, where: str) -> tuple:
    """(index, source, h, w, map bytes, past, futures, tags, map_bits) of one message, parsed by the protobuf
    runtime; ShardError naming `where` if it is malformed."""
    try:
        return _decode_upb(bytes(data))
    except DecodeError as e:
        raise ShardError(f"{where}: corrupt sample message ({e})") from None


def _check_sizes(past: np.ndarray | None, futures: list, where: str) -> None:
    """ShardError naming `where` unless past holds PAST_LEN points and 1..5 futures FUTURE_LEN each."""
    n_fut = len(futures)
    if past is None or past.size != 2 * PAST_LEN or not 1 <= n_fut <= MAX_FUTURES:
        size = 0 if past is None else past.size
        raise ShardError(f"{where}: bad trajectory sizes (past {size // 2} points, {n_fut} futures)")
    for k, fut in enumerate(futures):
        if fut.size != 2 * FUTURE_LEN:
            raise ShardError(f"{where}: future {k} holds {fut.size // 2} points, expected {FUTURE_LEN}")


def _check_xy(points: np.ndarray, where: str) -> None:
    """ShardError naming `where` unless every coordinate of `points` (any shape, metres) is finite and at most
    XY_LIMIT from the present."""
    top = np.abs(points).max() if points.size else 0.0
    if top <= XY_LIMIT:  # False for NaN as well
        return
    a = np.asarray(points, np.float64)
    what = ("NaN" if np.isnan(a).any() else "infinite" if np.isinf(a).any()
            else f"{float(top):.4g} m from the present, beyond {XY_LIMIT:g} m")
    raise ShardError(f"{where}: a trajectory coordinate is {what} (not a plausible vehicle track)")


def _map_error(where: str, h: int, w: int) -> ShardError:
    if (h, w) != (MAP_SIZE, MAP_SIZE):
        return ShardError(f"{where}: map of {h} x {w} pixels, the schema's is {MAP_SIZE} x {MAP_SIZE}")
    return ShardError(f"{where}: map holds labels beyond 0..{LABELS - 1} (background, road, sidewalk, "
                      "crossing)")


def check_sample(sample: Sample, where: str) -> None:
    """ShardError naming `where` unless `sample` is one a shard may hold: a (360, 360) integer map of labels
    0..3, past (20, 2), futures (F, 40, 2) with F in 1..5, every coordinate finite and within XY_LIMIT m."""
    m = np.asarray(sample.map)
    if m.ndim != 2 or m.shape != (MAP_SIZE, MAP_SIZE) or m.dtype.kind not in "ui":
        raise _map_error(where, *(m.shape if m.ndim == 2 else (m.size, 1)))
    if m.max() >= LABELS or (m.dtype.kind == "i" and m.min() < 0):
        raise _map_error(where, MAP_SIZE, MAP_SIZE)
    past, futures = np.asarray(sample.past), np.asarray(sample.futures)
    if past.shape != (PAST_LEN, 2) or futures.ndim != 3 or futures.shape[1:] != (FUTURE_LEN, 2) \
            or not 1 <= len(futures) <= MAX_FUTURES:
        raise ShardError(f"{where}: past {past.shape} and futures {futures.shape}, expected ({PAST_LEN}, 2) "
                         f"and (1..{MAX_FUTURES}, {FUTURE_LEN}, 2)")
    _check_xy(np.concatenate([past.ravel(), futures.ravel()]), where)


def check_message(data: bytes | memoryview, where: str) -> int:
    """`check_sample` of one message without building the Sample (a packed map, 2 bits a pixel, holds labels
    0..3 only: it is not unpacked); returns the sample's index. ShardError naming `where`."""
    index, _, h, w, m, past, futures, _, bits = _fields(data, where)
    _check_sizes(past, futures, where)
    if (h, w) != (MAP_SIZE, MAP_SIZE):
        raise _map_error(where, h, w)
    if not (bits == 2 and 4 * len(m) == h * w) and unpack_map(m, bits, h, w, where).max() >= LABELS:
        raise _map_error(where, h, w)
    _check_xy(np.concatenate([past, *futures]), where)
    return int(index)


def decode(data: bytes | memoryview, where: str = "message") -> Sample:
    """Parse one message (bytes or a view of them) into a Sample; ShardError naming `where` if it is
    malformed (its values are checked by `check_sample` / `check_message`, not here)."""
    index, source, h, w, m, past, futures, tags, bits = _fields(data, where)
    labels = unpack_map(m, bits, h, w, where)
    _check_sizes(past, futures, where)
    n_fut = len(futures)
    return Sample(
        index=int(index),
        source=source,
        map=labels,
        past=past.astype(np.float32).reshape(PAST_LEN, 2),
        futures=np.array(futures, dtype=np.float32).reshape(n_fut, FUTURE_LEN, 2),
        tags=tags,
    )
