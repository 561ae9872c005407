"""The indexes of an MCAP file, read directly (https://mcap.dev/spec) and checked.

Readers of episode files find their messages through the file's own indexes: the footer and
the summary section (channels, chunk indexes, metadata indexes), then per chunk its header,
its records (decompressed and CRC-checked) and its message index records. Only what a reader
needs is parsed, with :mod:`struct` on the record layouts of the spec and the opcodes of
``mcap`` (:class:`mcap.opcode.Opcode`), into ``mcap``'s own :class:`~mcap.records.ChunkIndex`:
many times faster than ``mcap.reader`` for a reader that opens many files or reads a few
chunks of each. Every offset, length and count is checked against the file and the limits
here before it is used, so a damaged or forged file gives a ``ValueError`` (or
``struct.error``) naming the first problem, never an allocation of a forged size.
:func:`read_messages` gives messages in the order of ``mcap.reader``'s ``iter_messages``;
:func:`check_indexes` walks a whole file and checks every index against what it indexes.
"""

from __future__ import annotations

import os
import struct
import threading
from collections.abc import Callable, Container, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO, Any

import lz4.frame
import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import ChunkIndex
from mcap.writer import MCAP0_MAGIC

# ISA-L's CRC-32 (the zlib polynomial) is an order of magnitude faster than zlib's; isal comes
# with the [torch] extra, not with schemas, hence zlib's as the fallback.
try:
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - exercised only without isal
    from zlib import crc32

MAGIC = MCAP0_MAGIC
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA = int(Opcode.HEADER), int(Opcode.FOOTER), int(Opcode.SCHEMA)
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = int(Opcode.CHANNEL), int(Opcode.MESSAGE), int(Opcode.CHUNK)
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX = int(Opcode.MESSAGE_INDEX), int(Opcode.CHUNK_INDEX)
_OP_STATISTICS, _OP_METADATA = int(Opcode.STATISTICS), int(Opcode.METADATA)
_OP_METADATA_INDEX, _OP_SUMMARY_OFFSET = int(Opcode.METADATA_INDEX), int(Opcode.SUMMARY_OFFSET)
_OP_DATA_END = int(Opcode.DATA_END)

_FOOTER = struct.Struct("<BQQQI")  # opcode, record length, summary_start, offsets, crc
_DATA_END = struct.Struct("<BQI")  # opcode, record length, data section crc
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHANNEL_IDS = struct.Struct("<HH")  # channel id, schema id
_CHUNK_INDEX = struct.Struct("<QQQQI")  # start, end time, chunk offset and length, offsets size
_INDEX_OFFSET = struct.Struct("<HQ")  # channel id, message index offset
_SIZES = struct.Struct("<QQ")  # (compressed, uncompressed) or (offset, length)
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, compression
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, records length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log/publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_STATISTICS = struct.Struct("<QHIIIIQQ")  # messages, schemas, channels, attachments, ...
_SUMMARY_OFFSET = struct.Struct("<BQQ")  # group opcode, group start, group length

#: Bytes of the footer and the closing magic.
TAIL_SIZE = _FOOTER.size + len(MAGIC)
#: Bytes of a DataEnd record.
DATA_END_SIZE = _DATA_END.size
#: Bytes of a Message record before its data.
MESSAGE_HEAD_SIZE = _MESSAGE_HEAD.size
#: Compressions a chunk may use.
CHUNK_COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "")
#: Largest uncompressed chunk a reader accepts. The writer closes a chunk once it holds
#: :data:`schemas.episode.CHUNK_SIZE` bytes and gives stream images chunks of their own, so
#: real chunks are a few MiB at most; a claim beyond this is a damaged or forged file, refused
#: before anything is allocated for it.
MAX_CHUNK_BYTES = 256 << 20
#: Largest summary section read (real ones are a few KiB).
MAX_SUMMARY_BYTES = 16 << 20
#: Largest ``episode`` metadata record read (real ones are well under 1 KiB).
MAX_METADATA_BYTES = 1 << 20
#: Most chunks an episode file may have (a v1 episode has about 20).
MAX_CHUNKS = 100_000

_LOCAL = threading.local()


@dataclass(frozen=True)
class SummaryIndex:
    """What a file's summary section says that a reader needs to find messages.

    Every chunk index has been checked against the file (see :func:`read_summary_index`).
    """

    channels: dict[str, int]  # topic -> channel id, of the channels that have a schema
    chunks: tuple[ChunkIndex, ...]  # chunk index records, in file order
    metadata: tuple[dict[str, str], ...]  # the metadata records of the name asked for
    size: int  # bytes of the file
    data_end: int  # where the data section's DataEnd record starts (chunks lie before it)
    channel_schemas: dict[int, tuple[str, str | None]] = field(default_factory=dict)  # every
    # channel: id -> (topic, name of its schema; None for a channel without one)


# --------------------------------------------------------------------------- fields


def _string(buf: Any, at: int, end: int) -> tuple[str, int]:
    """The length-prefixed UTF-8 string at ``buf[at:]`` (within ``end``), and where it ends."""
    if at + 4 > end:
        raise ValueError("a string runs past its record")
    (n,) = _U32.unpack_from(buf, at)
    stop = at + 4 + n
    if stop > end:
        raise ValueError("a string runs past its record")
    return bytes(buf[at + 4 : stop]).decode(), stop


def _string_map(buf: Any, at: int, end: int) -> dict[str, str]:
    if at + 4 > end:
        raise ValueError("a map runs past its record")
    (n,) = _U32.unpack_from(buf, at)
    at, stop = at + 4, at + 4 + n
    if stop > end:
        raise ValueError("a map runs past its record")
    out = {}
    while at < stop:
        key, at = _string(buf, at, stop)
        out[key], at = _string(buf, at, stop)
    return out


def walk_records(buf: Any, start: int, stop: int, what: str) -> list[tuple[int, int, int]]:
    """``(opcode, offset, body length)`` of the records that fill ``buf[start:stop]``.

    Raises:
        ValueError: A record runs past ``stop`` (``what`` names the section in the message).
    """
    out = []
    at = start
    while at < stop:
        if at + 9 > stop:
            raise ValueError(f"a record header at {at} runs past the {what}")
        op, length = _RECORD_HEAD.unpack_from(buf, at)
        if length > stop - at - 9:
            raise ValueError(f"a record at {at} runs past the {what} ({length} bytes)")
        out.append((op, at, length))
        at += 9 + length
    return out


# --------------------------------------------------------------------------- footer, summary


def footer(tail: bytes) -> tuple[int, int, int, bytes]:
    """The footer in the last :data:`TAIL_SIZE` bytes of a file: ``(summary_start,
    summary_offset_start, summary_crc, crc-covered footer bytes)``."""
    if len(tail) != TAIL_SIZE or tail[-len(MAGIC) :] != MAGIC:
        raise ValueError("no MCAP end magic (truncated file?)")
    opcode, length, start, offsets, crc = _FOOTER.unpack(tail[: _FOOTER.size])
    if opcode != _OP_FOOTER or length != _FOOTER.size - 9:
        raise ValueError("no MCAP footer (truncated file?)")
    return start, offsets, crc, tail[: _FOOTER.size - 4]


def check_summary(f: IO[bytes], size: int) -> tuple[int, bytes]:
    """Verify the magic, the footer and the summary section's CRC of a file of ``size``
    bytes; return where the summary starts and its bytes (up to the footer)."""
    if size < len(MAGIC) + _DATA_END.size + TAIL_SIZE:
        raise ValueError(f"file too short for an MCAP file ({size} bytes)")
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise ValueError("not an MCAP file (bad magic)")
    f.seek(size - TAIL_SIZE)
    start, _, crc, covered = footer(f.read(TAIL_SIZE))
    if start == 0:
        raise ValueError("the file has no summary section")
    if not len(MAGIC) + _DATA_END.size <= start <= size - TAIL_SIZE:
        raise ValueError(f"summary offset {start} out of range")
    if crc == 0:
        raise ValueError("the summary section has no CRC")
    if size - TAIL_SIZE - start > MAX_SUMMARY_BYTES:
        raise ValueError(
            f"summary section of {size - TAIL_SIZE - start} bytes (at most {MAX_SUMMARY_BYTES})"
        )
    f.seek(start)
    summary = f.read(size - TAIL_SIZE - start)
    if len(summary) != size - TAIL_SIZE - start:
        raise ValueError("the summary section is truncated")
    actual = crc32(covered, crc32(summary))
    if actual != crc:
        raise ValueError(f"summary CRC mismatch (stored {crc:#010x}, computed {actual:#010x})")
    return start, summary


def check_data_section(f: IO[bytes], summary_start: int) -> None:
    """Verify the data section's CRC (covers the header, every chunk and the metadata)."""
    end = summary_start - _DATA_END.size
    f.seek(end)
    opcode, length, crc = _DATA_END.unpack(f.read(_DATA_END.size))
    if opcode != _OP_DATA_END or length != 4:
        raise ValueError("no DataEnd record before the summary")
    if crc == 0:
        raise ValueError("the data section has no CRC")
    f.seek(0)
    actual = 0
    remaining = end
    while remaining:
        block = f.read(min(remaining, 1 << 22))
        if not block:
            raise ValueError("unexpected end of data section")
        actual = crc32(block, actual)
        remaining -= len(block)
    if actual != crc:
        raise ValueError(f"data section CRC mismatch (stored {crc:#010x}, computed {actual:#010x})")


def section_crcs(f: IO[bytes]) -> tuple[int, int, int]:
    """``(size, data section CRC, summary section CRC)`` of an open file, read from its
    DataEnd record and footer (two small reads); both CRCs must be there."""
    size = os.fstat(f.fileno()).st_size
    if size < len(MAGIC) + _DATA_END.size + TAIL_SIZE:
        raise ValueError(f"file too short for an MCAP file ({size} bytes)")
    f.seek(size - TAIL_SIZE)
    start, _, summary_crc, _ = footer(f.read(TAIL_SIZE))
    if not len(MAGIC) + _DATA_END.size <= start <= size - TAIL_SIZE:
        raise ValueError(f"summary offset {start} out of range")
    f.seek(start - _DATA_END.size)
    opcode, length, data_crc = _DATA_END.unpack(f.read(_DATA_END.size))
    if opcode != _OP_DATA_END or length != 4:
        raise ValueError("no DataEnd record before the summary")
    if not (data_crc and summary_crc):
        raise ValueError("the file has no data or summary CRC")
    return size, data_crc, summary_crc


def read_summary_index(f: IO[bytes], metadata_name: str) -> SummaryIndex:
    """The channels, chunk indexes and metadata records named ``metadata_name`` of an open
    MCAP file.

    The summary section is read in one piece after the footer, its CRC checked, and only the
    records needed are parsed (of schemas only their names; statistics are skipped). Every
    offset, length and count is checked against the file's length and the limits of this
    module (:func:`check_chunk_index`) before it is used; the metadata records are read from
    where their indexes point. Raises ``ValueError`` (or ``struct.error``) for a damaged or foreign
    file.
    """
    size = os.fstat(f.fileno()).st_size
    start, data = check_summary(f, size)
    data_end = start - _DATA_END.size
    channels: dict[str, int] = {}
    channel_ids: dict[int, tuple[str, int]] = {}
    schema_names: dict[int, str] = {}
    chunks: list[ChunkIndex] = []
    metadata_at: list[tuple[int, int]] = []
    at = 0
    previous_end = 0
    while at < len(data):
        if at + 9 > len(data):
            raise ValueError("a summary record runs past the footer")
        op = data[at]
        (length,) = _U64.unpack_from(data, at + 1)
        body, end = at + 9, at + 9 + length
        if end > len(data):
            raise ValueError("a summary record runs past the footer")
        if op == _OP_CHANNEL:
            if body + _CHANNEL_IDS.size > end:
                raise ValueError("a channel record is truncated")
            cid, schema_id = _CHANNEL_IDS.unpack_from(data, body)
            topic, _ = _string(data, body + _CHANNEL_IDS.size, end)
            if schema_id != 0:
                channels[topic] = cid
            channel_ids[cid] = (topic, schema_id)
        elif op == _OP_SCHEMA:
            if body + 2 > end:
                raise ValueError("a schema record is truncated")
            (schema_id,) = _U16.unpack_from(data, body)
            schema_names[schema_id], _ = _string(data, body + 2, end)
        elif op == _OP_CHUNK_INDEX:
            if body + _CHUNK_INDEX.size > end:
                raise ValueError("a chunk index record is truncated")
            t0, t1, offset, chunk_length, n = _CHUNK_INDEX.unpack_from(data, body)
            k = body + _CHUNK_INDEX.size
            if n % _INDEX_OFFSET.size or k + n + 8 > end:
                raise ValueError("bad message index offsets in a chunk index")
            offsets = dict(_INDEX_OFFSET.iter_unpack(data[k : k + n]))
            if len(offsets) != n // _INDEX_OFFSET.size:
                raise ValueError("a chunk index lists a channel twice")
            (index_length,) = _U64.unpack_from(data, k + n)
            compression, k = _string(data, k + n + 8, end)
            if k + _SIZES.size > end:
                raise ValueError("a chunk index record is truncated")
            compressed, uncompressed = _SIZES.unpack_from(data, k)
            ci = ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=index_length,
                compression=compression,
                compressed_size=compressed,
                uncompressed_size=uncompressed,
            )
            check_chunk_index(ci, data_end, previous_end)
            previous_end = offset + chunk_length + index_length
            chunks.append(ci)
            if len(chunks) > MAX_CHUNKS:
                raise ValueError(f"more than {MAX_CHUNKS} chunks")
        elif op == _OP_METADATA_INDEX:
            if body + _SIZES.size > end:
                raise ValueError("a metadata index record is truncated")
            offset, record_length = _SIZES.unpack_from(data, body)
            name, _ = _string(data, body + _SIZES.size, end)
            if name == metadata_name:
                metadata_at.append((offset, record_length))
        at = end
    records = []
    for offset, record_length in metadata_at:
        if not len(MAGIC) <= offset <= data_end or record_length > data_end - offset:
            raise ValueError("a metadata index points outside the data section")
        if not 9 <= record_length <= MAX_METADATA_BYTES:
            raise ValueError(f"a metadata index has a bad record length ({record_length})")
        f.seek(offset)
        record = f.read(record_length)
        if len(record) != record_length:
            raise ValueError("a metadata index has a bad record length")
        if record[0] != _OP_METADATA or _U64.unpack_from(record, 1)[0] != record_length - 9:
            raise ValueError("a metadata index does not point at a metadata record")
        name, k = _string(record, 9, record_length)
        if name == metadata_name:
            records.append(_string_map(record, k, record_length))
    channel_schemas: dict[int, tuple[str, str | None]] = {}
    for cid, (topic, schema_id) in channel_ids.items():
        if schema_id != 0 and schema_id not in schema_names:
            raise ValueError(f"channel {topic} names an undeclared schema {schema_id}")
        channel_schemas[cid] = (topic, schema_names.get(schema_id) if schema_id else None)
    return SummaryIndex(channels, tuple(chunks), tuple(records), size, data_end, channel_schemas)


# --------------------------------------------------------------------------- chunks


def chunk_header_size(compression: str) -> int:
    """Bytes of a Chunk record before its compressed records (opcode and length included)."""
    return _CHUNK_HEAD.size + len(compression.encode()) + 8


def check_chunk_index(ci: ChunkIndex, data_end: int, previous_end: int = 0) -> None:
    """Check one chunk index record against the file it came from, whose data section ends
    (its DataEnd record starts) at ``data_end``; the previous chunk and its message indexes end
    at ``previous_end``. Raises ``ValueError`` naming the first field out of range.

    The chunk and its message index records must lie inside the data section, after the
    previous chunk, the message index offsets inside those records, the sizes within
    :data:`MAX_CHUNK_BYTES` and consistent with the chunk's length, the compression one of
    :data:`CHUNK_COMPRESSIONS`, and the time range ordered.
    """
    start, length, index_length = ci.chunk_start_offset, ci.chunk_length, ci.message_index_length
    where = f"chunk index of the chunk at {start}"
    if ci.compression not in CHUNK_COMPRESSIONS:
        raise ValueError(f"{where}: unsupported compression {ci.compression!r}")
    head = chunk_header_size(ci.compression)
    if not max(len(MAGIC), previous_end) <= start < data_end:
        raise ValueError(
            f"{where}: chunk start out of range (data section {max(len(MAGIC), previous_end)}"
            f"..{data_end})"
        )
    if not head <= length <= data_end - start:
        raise ValueError(
            f"{where}: chunk length {length} out of range (data section ends at {data_end})"
        )
    if index_length > data_end - start - length:
        raise ValueError(f"{where}: message index length {index_length} runs past the data section")
    if ci.compressed_size != length - head:
        raise ValueError(
            f"{where}: compressed size {ci.compressed_size} does not fit its chunk length {length}"
        )
    if ci.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(
            f"{where}: {ci.uncompressed_size} uncompressed bytes (at most {MAX_CHUNK_BYTES})"
        )
    if ci.compression == "" and ci.uncompressed_size != ci.compressed_size:
        raise ValueError(f"{where}: an uncompressed chunk with two sizes")
    if ci.message_start_time > ci.message_end_time:
        raise ValueError(f"{where}: message start time after its end time")
    first, last = start + length, start + length + index_length - _MESSAGE_INDEX_HEAD.size
    for cid, offset in ci.message_index_offsets.items():
        if not first <= offset <= last:
            raise ValueError(
                f"{where}: message index of channel {cid} at {offset} lies outside its "
                f"message index records ({first}..{first + index_length})"
            )


def chunk_message_count(ci: ChunkIndex) -> int | None:
    """How many messages the message index records of a chunk list, from the length its chunk
    index declares for them (each record is a header and 16 bytes a message); None for a chunk
    without message indexes. Raises ``ValueError`` for a length that fits no such records."""
    channels = len(ci.message_index_offsets)
    if not channels:
        return None
    entries = ci.message_index_length - channels * _MESSAGE_INDEX_HEAD.size
    if entries < 0 or entries % 16:
        raise ValueError(
            f"chunk index of the chunk at {ci.chunk_start_offset}: message index length "
            f"{ci.message_index_length} fits no message index records of {channels} channels"
        )
    return entries // 16


def check_chunk_budget(
    chunks: Iterable[ChunkIndex],
    channels: Container[int],
    *,
    per_message: int,
    per_file: int,
    what: str,
) -> None:
    """Check what the chunk indexes declare for the chunks that hold messages of ``channels``
    (or may: a chunk without message indexes), before any of them is read.

    Each such chunk may declare at most ``per_message`` bytes (and a message header) for each
    message its message indexes list, and all of them together at most ``per_file``
    uncompressed bytes. Raises ``ValueError`` naming the first chunk (or the file) over its
    budget; ``what`` names the messages, e.g. ``"image"``.
    """
    total = 0
    for ci in chunks:
        offsets = ci.message_index_offsets
        if offsets and not any(cid in channels for cid in offsets):
            continue
        n = chunk_message_count(ci)
        if n is not None and ci.uncompressed_size > n * (per_message + _MESSAGE_HEAD.size):
            raise ValueError(
                f"the chunk at {ci.chunk_start_offset} declares {ci.uncompressed_size} bytes "
                f"for {n} message(s) (at most {per_message} bytes for each {what})"
            )
        total += ci.uncompressed_size
        if total > per_file:
            raise ValueError(
                f"the chunks holding {what}s declare more than {per_file} bytes (at most "
                f"{per_file} a file)"
            )


def check_message_size(data: Any, limit: int, what: str, log_time: int) -> None:
    """Refuse a message of more than ``limit`` bytes (from its record's declared length,
    before it is decoded); ``what`` and ``log_time`` name it in the error."""
    if len(data) > limit:
        raise ValueError(f"{what} at log time {log_time} has {len(data)} bytes (at most {limit})")


def read_chunk_header(f: IO[bytes], ci: ChunkIndex) -> None:
    """Check that the Chunk record ``ci`` points at is the chunk it describes (opcode, record
    length, times, sizes, compression and, for zstd, the frame's content size).

    Raises ``ValueError`` for a disagreement. ``ci`` must have passed :func:`check_chunk_index`.
    """
    where = f"chunk at {ci.chunk_start_offset}"
    head = chunk_header_size(ci.compression)
    f.seek(ci.chunk_start_offset)
    raw = f.read(head + 18)  # the header and the start of a zstd frame header
    if len(raw) < head:
        raise ValueError(f"{where} is truncated")
    op, length, t0, t1, size, _, n = _CHUNK_HEAD.unpack_from(raw, 0)
    if op != _OP_CHUNK or length != ci.chunk_length - 9:
        raise ValueError(f"the chunk index does not point at a chunk of its length ({where})")
    if (t0, t1, size) != (ci.message_start_time, ci.message_end_time, ci.uncompressed_size):
        raise ValueError(f"{where} disagrees with its chunk index (times or uncompressed size)")
    if raw[_CHUNK_HEAD.size : _CHUNK_HEAD.size + n] != ci.compression.encode():
        raise ValueError(f"{where} disagrees with its chunk index (compression)")
    (records,) = _U64.unpack_from(raw, head - 8)
    if records != ci.compressed_size:
        raise ValueError(
            f"{where} holds {records} compressed bytes, its index says {ci.compressed_size}"
        )
    if ci.compression == "zstd":
        check_zstd_size(bytes(raw[head:]), size, where)


def check_zstd_size(frame: bytes, size: int, where: str) -> None:
    """A zstd frame whose header gives a content size must give ``size``: a decompressor
    allocates what the frame header says."""
    try:
        declared = zstandard.get_frame_parameters(frame).content_size
    except zstandard.ZstdError as exc:
        raise ValueError(f"{where}: not a zstd frame ({exc})") from None
    if declared not in (size, zstandard.CONTENTSIZE_UNKNOWN):
        raise ValueError(f"{where}: its zstd frame holds {declared} bytes, the chunk says {size}")


def _zstd() -> Any:
    """This thread's zstd decompressor (a context is costly to create once per chunk)."""
    dctx = getattr(_LOCAL, "zstd", None)
    if dctx is None:
        dctx = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return dctx


Allocate = Callable[[int], Any]


def decompress_chunk(
    data: Any, compression: str, size: int, crc: int, where: str, into: Allocate | None = None
) -> memoryview:
    """The records of a chunk, decompressed to exactly ``size`` bytes and CRC-checked (a
    ``crc`` of 0: none stored).

    Args:
        data: The chunk's compressed records.
        compression: Its compression, one of :data:`CHUNK_COMPRESSIONS`.
        size: Its uncompressed size; at most :data:`MAX_CHUNK_BYTES`.
        crc: Its CRC-32 of the uncompressed records.
        where: What errors call the chunk, e.g. ``"chunk at 123"``.
        into: Gives a writable buffer of at least ``n`` bytes for zstd chunks to decompress
            into (a new ``bytearray`` when None); other chunks need none.

    Returns:
        A view of the records (of ``data`` itself for an uncompressed chunk).
    """
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"{where}: {size} uncompressed bytes (at most {MAX_CHUNK_BYTES})")
    if compression == "zstd":
        check_zstd_size(bytes(data[:18]), size, where)
        records = memoryview(bytearray(size) if into is None else into(size))[:size]
        with _zstd().stream_reader(data, closefd=False) as reader:
            got = 0
            while got < size:
                k = reader.readinto(records[got:])
                if not k:
                    break
                got += k
            if got != size or reader.read(1):
                raise ValueError(f"{where} does not decompress to its {size} bytes")
    elif compression == "lz4":
        records = memoryview(lz4.frame.decompress(data))
    elif compression == "":
        records = memoryview(data)
    else:
        raise ValueError(f"{where}: unsupported compression {compression!r}")
    if len(records) != size:
        raise ValueError(f"{where} does not decompress to its {size} bytes")
    if crc and crc32(records) != crc:
        raise ValueError(f"{where}: chunk CRC mismatch")
    return records


def chunk_records(blob: Any, ci: ChunkIndex, into: Allocate | None = None) -> memoryview:
    """The decompressed, CRC-checked records of the Chunk record at the start of ``blob`` (its
    ``ci.chunk_length`` bytes, then maybe its message indexes), which ``ci`` describes.

    Every length in the chunk's header is checked against ``ci`` and the bytes there before
    it is used; ``into`` is as for :func:`decompress_chunk`.
    """
    if len(blob) < ci.chunk_length or ci.chunk_length < _CHUNK_HEAD.size:
        raise EOFError(f"chunk at {ci.chunk_start_offset} is truncated")
    op, length, _, _, size, crc, n = _CHUNK_HEAD.unpack_from(blob, 0)
    if op != _OP_CHUNK or length != ci.chunk_length - 9 or size != ci.uncompressed_size:
        raise ValueError("chunk index does not point at a chunk")
    at = _CHUNK_HEAD.size
    if at + n + 8 > ci.chunk_length:
        raise ValueError("chunk header runs past its chunk")
    compression = bytes(blob[at : at + n]).decode()
    at += n
    (n,) = _U64.unpack_from(blob, at)
    if n != ci.chunk_length - at - 8:
        raise ValueError(f"chunk records of {n} bytes do not fill its {ci.chunk_length} bytes")
    data = memoryview(blob)[at + 8 : at + 8 + n]
    return decompress_chunk(data, compression, size, crc, f"chunk at {ci.chunk_start_offset}", into)


def message_index(blob: Any, at: int, channel: int, records: int) -> list[list[int]]:
    """``[log_time, offset]`` pairs of the MessageIndex record at ``blob[at:]`` of channel
    ``channel``; every offset lies inside the chunk's ``records`` bytes."""
    if not 0 <= at <= len(blob) - _MESSAGE_INDEX_HEAD.size:
        raise ValueError(f"message index of channel {channel} lies outside its chunk's indexes")
    op, length, cid, n = _MESSAGE_INDEX_HEAD.unpack_from(blob, at)
    if op != _OP_MESSAGE_INDEX or cid != channel or n % 16 or length != n + 6:
        raise ValueError(f"bad message index record for channel {channel}")
    if at + _MESSAGE_INDEX_HEAD.size + n > len(blob):
        raise ValueError(f"message index of channel {channel} runs past its chunk's indexes")
    pairs = np.frombuffer(blob, dtype="<u8", count=n // 8, offset=at + _MESSAGE_INDEX_HEAD.size)
    if pairs.size and int(pairs[1::2].max()) > records - _MESSAGE_HEAD.size:
        raise ValueError(f"message index of channel {channel} points outside its chunk")
    return pairs.reshape(-1, 2).tolist()


def message_at(records: memoryview, at: int) -> tuple[int, int, memoryview]:
    """``(channel id, log time, data)`` of the Message record at ``records[at:]`` (no copy)."""
    if not 0 <= at <= len(records) - _MESSAGE_HEAD.size:
        raise ValueError(f"no message record at chunk offset {at}")
    op, length, cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(records, at)
    end = at + 9 + length
    if op != _OP_MESSAGE or end > len(records) or length < _MESSAGE_HEAD.size - 9:
        raise ValueError(f"no message record at chunk offset {at}")
    return cid, log_time, records[at + _MESSAGE_HEAD.size : end]


def chunk_messages(records: memoryview, where: str) -> Iterator[tuple[int, int, int, memoryview]]:
    """``(channel id, log time, offset, data)`` of every Message record of a chunk's
    decompressed ``records``, in file order (other records are skipped)."""
    for op, at, length in walk_records(records, 0, len(records), where):
        if op != _OP_MESSAGE:
            continue
        if length < _MESSAGE_HEAD.size - 9:
            raise ValueError(f"{where}: a message record at {at} is truncated")
        _, _, cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(records, at)
        yield cid, log_time, at, records[at + _MESSAGE_HEAD.size : at + 9 + length]


def read_messages(
    f: IO[bytes], chunks: Iterable[ChunkIndex], keep: Callable[[ChunkIndex, int, int], bool]
) -> list[tuple[int, int, memoryview]]:
    """``(channel id, log time, data)`` of the messages in ``chunks`` of an open file that
    ``keep(chunk index, channel id, log time)`` accepts, in log-time order, ties in file order
    (the order of ``mcap.reader.SeekingReader.iter_messages``).

    Each chunk is read, checked against its index, decompressed and CRC-checked once
    (:func:`chunk_records`); its records are walked in file order.
    """
    found = []
    for ci in chunks:
        f.seek(ci.chunk_start_offset)
        records = chunk_records(f.read(ci.chunk_length), ci)
        where = f"chunk at {ci.chunk_start_offset}"
        for cid, log_time, at, data in chunk_messages(records, where):
            if keep(ci, cid, log_time):
                found.append((log_time, ci.chunk_start_offset, at, cid, data))
    found.sort(key=lambda m: m[:3])
    return [(cid, log_time, data) for log_time, _, _, cid, data in found]


# --------------------------------------------------------------------------- whole-file check


def check_indexes(buf: bytes, chunks: tuple[ChunkIndex, ...], data_end: int) -> None:
    """Check every index of a whole MCAP file ``buf`` against what it indexes.

    The data section (which ends, its DataEnd record starts, at ``data_end``) is walked
    record by record; each chunk is decompressed and its messages listed. ``chunks`` (the
    summary's chunk indexes) must list exactly these chunks (offsets, lengths, times, sizes,
    compression, message index offsets and lengths), each chunk's message index records must
    list exactly its messages, the statistics must count what is there and the summary offsets
    must point at their groups. Raises ``ValueError`` for the first inconsistency.
    """
    records = walk_records(buf, len(MAGIC), data_end + _DATA_END.size, "data section")
    if not records or records[0][0] != _OP_HEADER:
        raise ValueError("the data section does not start with a Header record")
    if records[-1][:2] != (_OP_DATA_END, data_end) or records[-1][2] != 4:
        raise ValueError("the data section does not end with its DataEnd record")
    found_chunks: list[ChunkIndex] = []
    counts: dict[int, int] = {}
    times: list[int] = []
    metadata = 0
    k = 0
    while k < len(records):
        op, at, length = records[k]
        k += 1
        if op == _OP_METADATA:
            metadata += 1
            continue
        if op == _OP_MESSAGE_INDEX:
            raise ValueError(f"a message index at {at} follows no chunk")
        if op != _OP_CHUNK:
            continue
        where = f"chunk at {at}"
        if length < _CHUNK_HEAD.size - 9:
            raise ValueError(f"{where} is truncated")
        _, _, t0, t1, size, crc, n = _CHUNK_HEAD.unpack_from(buf, at)
        compression, head = _string(buf, at + _CHUNK_HEAD.size - 4, at + 9 + length)
        if head + 8 > at + 9 + length:
            raise ValueError(f"{where} is truncated")
        (compressed,) = _U64.unpack_from(buf, head)
        if compressed != at + 9 + length - head - 8:
            raise ValueError(f"{where}: its records length disagrees with its record length")
        # Only a chunk the (limit-checked) chunk index lists is decompressed.
        if len(found_chunks) >= len(chunks):
            raise ValueError(f"the chunk index lists {len(chunks)} chunks, the file holds more")
        listed = chunks[len(found_chunks)]
        if (listed.chunk_start_offset, listed.uncompressed_size) != (at, size):
            raise ValueError(f"the chunk index disagrees with the chunk at {at}")
        records_bytes = decompress_chunk(
            memoryview(buf)[head + 8 : at + 9 + length], compression, size, crc, where
        )
        messages: dict[int, set[tuple[int, int]]] = {}
        for cid, log_time, inner_at, _ in chunk_messages(records_bytes, where):
            messages.setdefault(cid, set()).add((log_time, inner_at))
            counts[cid] = counts.get(cid, 0) + 1
            times.append(log_time)
        stamps = [t for entries in messages.values() for t, _ in entries]
        if not stamps or (min(stamps), max(stamps)) != (t0, t1):
            raise ValueError(f"{where}: its time range is not that of its messages")
        offsets: dict[int, int] = {}
        index_start = at + 9 + length
        index_end = index_start
        while k < len(records) and records[k][0] == _OP_MESSAGE_INDEX:
            _, index_at, index_length = records[k]
            k += 1
            if index_length < 6:
                raise ValueError(f"a message index at {index_at} is truncated")
            cid, n = struct.unpack_from("<HI", buf, index_at + 9)
            if n != index_length - 6 or n % 16:
                raise ValueError(f"the message index at {index_at} has a bad length")
            entries = struct.unpack_from(f"<{n // 8}Q", buf, index_at + 15)
            listed = set(zip(entries[::2], entries[1::2], strict=True))
            if cid in offsets or listed != messages.get(cid, set()):
                raise ValueError(
                    f"the message index at {index_at} does not list the messages of channel "
                    f"{cid} in the {where}"
                )
            offsets[cid] = index_at
            index_end = index_at + 9 + index_length
        if set(offsets) != set(messages):
            raise ValueError(f"{where}: not every channel of its messages has a message index")
        found_chunks.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=at,
                chunk_length=9 + length,
                message_index_offsets=offsets,
                message_index_length=index_end - index_start,
                compression=compression,
                compressed_size=compressed,
                uncompressed_size=size,
            )
        )
    if len(found_chunks) != len(chunks):
        raise ValueError(
            f"the chunk index lists {len(chunks)} chunks, the file holds {len(found_chunks)}"
        )
    for listed, found in zip(chunks, found_chunks, strict=True):
        if listed != found:
            raise ValueError(
                f"the chunk index disagrees with the chunk at {found.chunk_start_offset}"
            )
    _check_summary_records(buf, data_end + _DATA_END.size, len(chunks), counts, times, metadata)


def _check_summary_records(
    buf: bytes,
    start: int,
    n_chunks_listed: int,
    counts: dict[int, int],
    times: list[int],
    metadata: int,
) -> None:
    """The statistics count what the data section holds; the summary offsets point at their
    groups; every message's channel is declared."""
    footer_at = len(buf) - TAIL_SIZE
    records = walk_records(buf, start, footer_at, "summary section")
    groups: dict[int, list[tuple[int, int]]] = {}
    offsets: list[tuple[int, int, int]] = []
    stats: tuple[int, ...] | None = None
    channels: set[int] = set()
    channel_schemas: set[int] = set()
    schema_ids: set[int] = set()
    schemas = 0
    for op, at, length in records:
        if op == _OP_SUMMARY_OFFSET:
            if length < _SUMMARY_OFFSET.size:
                raise ValueError(f"a summary offset at {at} is truncated")
            offsets.append(_SUMMARY_OFFSET.unpack_from(buf, at + 9))
            continue
        groups.setdefault(op, []).append((at, at + 9 + length))
        if op == _OP_STATISTICS:
            if length < _STATISTICS.size + 4 or stats is not None:
                raise ValueError("the statistics record is truncated or repeated")
            stats = _STATISTICS.unpack_from(buf, at + 9)
        elif op == _OP_CHANNEL:
            end = at + 9 + length
            if length < 4:
                raise ValueError(f"the channel record at {at} is truncated")
            cid, schema_id = _CHANNEL_IDS.unpack_from(buf, at + 9)
            _, k = _string(buf, at + 13, end)  # topic
            _, k = _string(buf, k, end)  # message encoding
            _string_map(buf, k, end)
            if k + 4 + _U32.unpack_from(buf, k)[0] != end:
                raise ValueError(f"the channel record at {at} has bytes after its fields")
            channels.add(cid)
            channel_schemas.add(schema_id)
        elif op == _OP_SCHEMA:
            end = at + 9 + length
            if length < 2:
                raise ValueError(f"the schema record at {at} is truncated")
            schema_ids.add(struct.unpack_from("<H", buf, at + 9)[0])
            _, k = _string(buf, at + 11, end)  # name
            _, k = _string(buf, k, end)  # encoding
            if k + 4 > end or k + 4 + _U32.unpack_from(buf, k)[0] != end:
                raise ValueError(f"the schema record at {at} has a bad data length")
            schemas += 1
    if channel_schemas - schema_ids - {0}:
        raise ValueError(f"channels name undeclared schemas {sorted(channel_schemas - schema_ids)}")
    first_offset = next((at for op, at, _ in records if op == _OP_SUMMARY_OFFSET), 0)
    if _U64.unpack_from(buf, footer_at + 17)[0] != first_offset:
        raise ValueError("the footer's summary offset start does not point at the summary offsets")
    if set(counts) - channels:
        raise ValueError(f"messages on undeclared channels {sorted(set(counts) - channels)}")
    if stats is None:
        raise ValueError("the summary has no statistics record")
    n_messages, n_schemas, n_channels, _, n_metadata, n_chunks, t0, t1 = stats
    expected = (
        sum(counts.values()),
        schemas,
        len(channels),
        metadata,
        n_chunks_listed,
        min(times, default=0),
        max(times, default=0),
    )
    if (n_messages, n_schemas, n_channels, n_metadata, n_chunks, t0, t1) != expected:
        raise ValueError("the statistics record does not count what the file holds")
    for op, group_start, group_length in offsets:
        spans = groups.get(op)
        if spans is None:  # an empty group (the writer lists the attachment index's)
            ok = group_length == 0 and start <= group_start <= footer_at
        else:
            ok = (group_start, group_length) == (spans[0][0], spans[-1][1] - spans[0][0])
        if not ok:
            raise ValueError(f"the summary offset of opcode {op:#04x} does not point at its group")
