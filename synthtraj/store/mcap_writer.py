"""A lean MCAP writer for one channel: messages go straight into the chunk being built, as a list of the
caller's buffers, and are copied once, when the chunk is joined for compression.

The file layout is the one `mcap.writer.Writer` writes with chunking, statistics, chunk and metadata indexes
and summary offsets (header, chunks each followed by their message index, metadata, data end, summary with
schemas, channels, statistics, chunk indexes, metadata indexes and summary offsets, footer), so any MCAP
reader reads it. The non-message records are written with the `mcap` package's record classes. Chunks are zstd
level 1 (ZSTD_LEVEL) with parameters for a ~128 KiB input and a smaller hash table and longer matches
(ZSTD_TUNING): on these packed maps that writes faster than level 3 (the `mcap` writer's default) and ~5 %
smaller, and decompresses as fast (bench/generate.py).
Each chunk's zstd frame carries a content checksum (xxhash64 of the chunk's records), which every zstd
decoder, and so every MCAP reader, checks when it decompresses the chunk: a changed byte in a chunk fails to
decompress instead of decoding silently wrong. The MCAP chunk CRC (CRC32 of the same records) is left at 0
("not computed" in the spec): zlib's CRC32 costs as much as the compression itself (bench/generate.py
measures both), and the zstd checksum already covers those bytes. The data section CRC (the DataEnd record's
CRC32 of every byte before it, magic included: the compressed chunks, a few percent of those records) is
written, so a plain MCAP reader that validates CRCs (`mcap.reader.NonSeekingReader(f, validate_crcs=True)`)
also catches a changed byte between the chunks (message indexes, metadata).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_INDEX = struct.Struct("<BQHI")  # opcode, record length, channel id, entries length
ZSTD_LEVEL = 1  # one 2000-sample shard: 107 us CPU per sample to write and 3727 B, against 123 us and 3841 B
# at level 3 (both untuned); decompression the same (20.5 against 20.9 us per sample)
ZSTD_TUNING = {"hash_log": 11, "min_match": 7}  # level 1's hash table (13) and match length (6) changed: the
# same shard 101 against 108 us and 3643 against 3727 B; KITTI's converted maps within 1 % (bench/generate.py)


def zstd_params(message_size: int = 1 << 17, checksum: bool = True) -> zstandard.ZstdCompressionParameters:
    """The chunk compressor's parameters: ZSTD_LEVEL tuned for inputs of `message_size` bytes, with the
    frame's content checksum unless `checksum` is False (bench/generate.py measures its cost)."""
    return zstandard.ZstdCompressionParameters.from_level(ZSTD_LEVEL, source_size=message_size,
                                                          write_checksum=checksum, **ZSTD_TUNING)


class McapWriter:
    """Write one protobuf channel into an MCAP stream: start -> add (log time, payload buffers) ... ->
    add_metadata -> finish. Schema id and channel id are 1. `chunk_size`: bytes of records per chunk
    (a chunk is closed once it holds more); `message_size`: the typical payload size the compressor is tuned
    for."""

    def __init__(self, stream: BinaryIO, schema: Schema, channel: Channel, library: str,
                 chunk_size: int = 1 << 20, message_size: int = 1 << 17) -> None:
        self.stream = stream
        self.schema, self.channel = schema, channel
        self.chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(compression_params=zstd_params(message_size))
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._count = 0
        self._start_time = self._end_time = 0
        self._meta_count = 0
        self._crc = 0  # CRC32 of the data section written so far
        self._out(MAGIC)
        self._write(Header(profile="", library=library))
        head = RecordBuilder()  # schema and channel open the first chunk, as mcap's writer does
        schema.write(head)
        channel.write(head)
        self._new_chunk(head.end())

    def _new_chunk(self, first: bytes = b"") -> None:
        self._parts: list = [first] if first else []
        self._size = len(first)
        self._index: list[tuple[int, int]] = []  # (log time, offset in the chunk) of each message

    def _out(self, data: bytes) -> None:
        """Write bytes of the data section (their CRC32 goes into the DataEnd record)."""
        self._crc = zlib.crc32(data, self._crc)
        self.stream.write(data)

    def _write(self, record) -> int:
        """Write one record of the data section from the mcap package; returns its length in bytes."""
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self._out(data)
        return len(data)

    def add(self, log_time: int, payload: Sequence, size: int) -> None:
        """Add one message (publish time = log time, sequence = its number in the file): the concatenation of
        `payload`'s bytes-like buffers, `size` bytes in all (the buffers are kept until the chunk is
        written)."""
        if not self._index:
            self._chunk_start = self._chunk_end = log_time
        if not self._count:
            self._start_time = self._end_time = log_time
        self._chunk_start, self._chunk_end = min(self._chunk_start, log_time), max(self._chunk_end, log_time)
        self._start_time, self._end_time = min(self._start_time, log_time), max(self._end_time, log_time)
        self._index.append((log_time, self._size))
        self._parts.append(_MESSAGE.pack(Opcode.MESSAGE, 22 + size, self.channel.id, self._count, log_time,
                                         log_time))
        self._parts += payload
        self._size += 31 + size
        self._count += 1
        if self._size > self.chunk_size:
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        if not self._index:
            return
        data = b"".join(self._parts)
        packed = self._zstd.compress(data)
        offset = self.stream.tell()
        length = self._write(Chunk(compression="zstd", data=packed, message_start_time=self._chunk_start,
                                   message_end_time=self._chunk_end, uncompressed_crc=0,
                                   uncompressed_size=len(data)))
        index_offset = self.stream.tell()
        entries = struct.pack(f"<{2 * len(self._index)}Q", *(v for e in self._index for v in e))
        self._out(_MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 6 + len(entries), self.channel.id, len(entries))
                  + entries)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=offset,
            chunk_length=length, message_index_offsets={self.channel.id: index_offset},
            message_index_length=self.stream.tell() - index_offset, compression="zstd",
            compressed_size=len(packed), uncompressed_size=len(data)))
        self._new_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (after the messages written so far), indexed in the summary."""
        self._flush_chunk()
        offset = self.stream.tell()
        length = self._write(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._meta_count += 1

    def finish(self) -> None:
        """Close the last chunk and write the data end, the summary and the footer (the stream stays open)."""
        self._flush_chunk()
        end = RecordBuilder()
        DataEnd(data_section_crc=self._crc).write(end)
        self.stream.write(end.end())
        start = self.stream.tell()
        stats = Statistics(message_count=self._count, schema_count=1, channel_count=1, attachment_count=0,
                           metadata_count=self._meta_count, chunk_count=len(self._chunk_indexes),
                           message_start_time=self._start_time, message_end_time=self._end_time,
                           channel_message_counts={self.channel.id: self._count})
        summary, offsets = RecordBuilder(), []
        for opcode, records in [(Opcode.SCHEMA, [self.schema]), (Opcode.CHANNEL, [self.channel]),
                                (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.ATTACHMENT_INDEX, []),
                                (Opcode.METADATA_INDEX, self._metadata_indexes)]:
            group = summary.count
            for r in records:
                r.write(summary)
            if records:  # no offset for an empty group (the attachment index): `mcap doctor` flags one
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + group,
                                             group_length=summary.count - group))
        offset_start = start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, start, offset_start), zlib.crc32(data))
        self.stream.write(data)
        footer = RecordBuilder()
        Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc).write(footer)
        self.stream.write(footer.end() + MAGIC)
