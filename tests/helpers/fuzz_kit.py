"""Tools of the fuzz suite (and of ``benchmarks/bench_fuzz.py``).

- MCAP surgery: every record of an episode file located, any integer field of the summary and
  of the data section's record headers rewritten in place, chunk contents rewritten, and the
  file laid out again (offsets, sizes and every CRC recomputed), so that forged files pass
  every checksum and only the reader's own checks can refuse them.
- Byte mutators of whole files (flips, truncation, splices, zeroed runs).
- Hostile manifests (JSON mutations of a real manifest).
- A grammar-aware mutator of STL formula texts.

Every random choice takes an explicit :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zstandard

MAGIC = b"\x89MCAP0\r\n"
FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc
TAIL = FOOTER.size + len(MAGIC)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 7, 8, 9, 10
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 11, 12, 13, 14, 15
_FORMATS = {"B": 1, "H": 2, "I": 4, "Q": 8}


@dataclass(frozen=True)
class Record:
    """One MCAP record: opcode, where its opcode byte is, and its body length."""

    op: int
    at: int
    length: int

    @property
    def body(self) -> int:
        return self.at + 9

    @property
    def end(self) -> int:
        return self.at + 9 + self.length


@dataclass(frozen=True)
class Field:
    """An integer field of a record: what it is, where it lies and its struct format."""

    name: str  # e.g. "chunk_index[0].chunk_length"
    at: int
    fmt: str  # one of B, H, I, Q (little-endian)

    def get(self, data: bytes) -> int:
        return struct.unpack_from("<" + self.fmt, data, self.at)[0]


def walk(data: bytes, start: int, stop: int) -> list[Record]:
    """The records in ``data[start:stop]``, one after the other."""
    out = []
    at = start
    while at < stop:
        op = data[at]
        (length,) = struct.unpack_from("<Q", data, at + 1)
        out.append(Record(op, at, length))
        at += 9 + length
    return out


def footer(data: bytes) -> tuple[int, int, int]:
    """``(summary_start, summary_offset_start, footer_at)``."""
    at = len(data) - TAIL
    _, _, start, offsets, _ = FOOTER.unpack_from(data, at)
    return start, offsets, at


def data_records(data: bytes) -> list[Record]:
    """The records of the data section, Header to DataEnd."""
    start, _, _ = footer(data)
    return walk(data, len(MAGIC), start)


def summary_records(data: bytes) -> list[Record]:
    """The records of the summary section (and summary offset section), before the footer."""
    start, _, at = footer(data)
    return walk(data, start, at)


def crc_layout(data: bytes) -> tuple[int, int, int]:
    """``(data_end_at, summary_start, footer_at)`` of an intact file: where its CRCs lie and
    what they cover."""
    start, _, at = footer(data)
    end = next(r for r in walk(data, len(MAGIC), start) if r.op == OP_DATA_END)
    return end.at, start, at


def fix_crcs(data: bytes | bytearray, layout: tuple[int, int, int] | None = None) -> bytes:
    """``data`` with its data-section and summary CRCs recomputed (at the places ``layout``
    gives, by default those of ``data`` itself)."""
    out = bytearray(data)
    end_at, start, at = layout if layout is not None else crc_layout(out)
    struct.pack_into("<I", out, end_at + 9, zlib.crc32(out[:end_at]))
    crc = zlib.crc32(out[start : at + FOOTER.size - 4])
    struct.pack_into("<I", out, at + FOOTER.size - 4, crc)
    return bytes(out)


def forge(data: bytes, f: Field, value: int, *more: tuple[Field, int]) -> bytes:
    """``data`` with field ``f`` set to ``value`` (masked to its width), and each of the
    ``more`` pairs likewise, the CRCs recomputed over the original layout: the file passes
    every checksum."""
    layout = crc_layout(data)
    out = bytearray(data)
    for g, v in ((f, value), *more):
        struct.pack_into("<" + g.fmt, out, g.at, v & ((1 << (8 * _FORMATS[g.fmt])) - 1))
    return fix_crcs(out, layout)


def field_named(data: bytes, name: str) -> Field:
    """The field of :func:`int_fields` called ``name``."""
    return next(f for f in int_fields(data) if f.name == name)


def _string_fields(data: bytes, name: str, at: int) -> tuple[list[Field], int]:
    """The length field of a string at ``at`` and where the string ends."""
    (n,) = struct.unpack_from("<I", data, at)
    return [Field(f"{name}.length", at, "I")], at + 4 + n


def _map_fields(data: bytes, name: str, at: int) -> tuple[list[Field], int]:
    (n,) = struct.unpack_from("<I", data, at)
    fields = [Field(f"{name}.bytes", at, "I")]
    k, stop = at + 4, at + 4 + n
    i = 0
    while k < stop:
        key, k = _string_fields(data, f"{name}[{i}].key", k)
        value, k = _string_fields(data, f"{name}[{i}].value", k)
        fields += key + value
        i += 1
    return fields, stop


def record_fields(data: bytes, rec: Record, name: str) -> list[Field]:
    """The integer fields of one record that give a size, an offset, a count, an id or a time
    (its length first)."""
    fields = [Field(f"{name}.length", rec.at + 1, "Q")]
    b = rec.body
    if rec.op == OP_CHUNK_INDEX:
        fields += [
            Field(f"{name}.message_start_time", b, "Q"),
            Field(f"{name}.message_end_time", b + 8, "Q"),
            Field(f"{name}.chunk_start_offset", b + 16, "Q"),
            Field(f"{name}.chunk_length", b + 24, "Q"),
            Field(f"{name}.message_index_offsets.bytes", b + 32, "I"),
        ]
        (n,) = struct.unpack_from("<I", data, b + 32)
        for i in range(n // 10):
            fields.append(Field(f"{name}.message_index_offsets[{i}].channel", b + 36 + 10 * i, "H"))
            fields.append(Field(f"{name}.message_index_offsets[{i}].offset", b + 38 + 10 * i, "Q"))
        k = b + 36 + n
        fields.append(Field(f"{name}.message_index_length", k, "Q"))
        more, k = _string_fields(data, f"{name}.compression", k + 8)
        fields += more
        fields += [Field(f"{name}.compressed_size", k, "Q")]
        fields += [Field(f"{name}.uncompressed_size", k + 8, "Q")]
    elif rec.op == OP_CHUNK:
        fields += [
            Field(f"{name}.message_start_time", b, "Q"),
            Field(f"{name}.message_end_time", b + 8, "Q"),
            Field(f"{name}.uncompressed_size", b + 16, "Q"),
        ]
        more, k = _string_fields(data, f"{name}.compression", b + 28)
        fields += more + [Field(f"{name}.records_length", k, "Q")]
    elif rec.op == OP_MESSAGE_INDEX:
        fields += [
            Field(f"{name}.channel", b, "H"),
            Field(f"{name}.records_bytes", b + 2, "I"),
        ]
        (n,) = struct.unpack_from("<I", data, b + 2)
        for i in range(min(n // 16, 4)):  # the first entries are enough
            fields.append(Field(f"{name}[{i}].log_time", b + 6 + 16 * i, "Q"))
            fields.append(Field(f"{name}[{i}].offset", b + 14 + 16 * i, "Q"))
    elif rec.op == OP_METADATA_INDEX:
        fields += [Field(f"{name}.offset", b, "Q"), Field(f"{name}.record_length", b + 8, "Q")]
        fields += _string_fields(data, f"{name}.name", b + 16)[0]
    elif rec.op == OP_METADATA:
        more, k = _string_fields(data, f"{name}.name", b)
        fields += more + _map_fields(data, f"{name}.metadata", k)[0]
    elif rec.op == OP_CHANNEL:
        fields += [Field(f"{name}.id", b, "H"), Field(f"{name}.schema_id", b + 2, "H")]
        more, k = _string_fields(data, f"{name}.topic", b + 4)
        fields += more
        more, k = _string_fields(data, f"{name}.message_encoding", k)
        fields += more + _map_fields(data, f"{name}.metadata", k)[0]
    elif rec.op == OP_SCHEMA:
        fields += [Field(f"{name}.id", b, "H")]
        more, k = _string_fields(data, f"{name}.name", b + 2)
        fields += more
        more, k = _string_fields(data, f"{name}.encoding", k)
        fields += more + [Field(f"{name}.data.length", k, "I")]
    elif rec.op == OP_STATISTICS:
        fields += [
            Field(f"{name}.message_count", b, "Q"),
            Field(f"{name}.schema_count", b + 8, "H"),
            Field(f"{name}.channel_count", b + 10, "I"),
            Field(f"{name}.chunk_count", b + 22, "I"),
        ]
    elif rec.op == OP_SUMMARY_OFFSET:
        fields += [
            Field(f"{name}.group_start", b + 1, "Q"),
            Field(f"{name}.group_length", b + 9, "Q"),
        ]
    elif rec.op == OP_DATA_END:
        pass
    return fields


_NAMES = {
    OP_HEADER: "header",
    OP_SCHEMA: "schema",
    OP_CHANNEL: "channel",
    OP_CHUNK: "chunk",
    OP_MESSAGE_INDEX: "message_index",
    OP_CHUNK_INDEX: "chunk_index",
    OP_STATISTICS: "statistics",
    OP_METADATA: "metadata",
    OP_METADATA_INDEX: "metadata_index",
    OP_SUMMARY_OFFSET: "summary_offset",
    OP_DATA_END: "data_end",
}


def int_fields(data: bytes) -> list[Field]:
    """Every integer field a reader takes a size, offset, count, id or time from: of every
    record of the data section (outside chunks) and of the summary, and of the footer."""
    fields: list[Field] = []
    counts: Counter[int] = Counter()
    for rec in [*data_records(data), *summary_records(data)]:
        name = f"{_NAMES.get(rec.op, f'op{rec.op:#x}')}[{counts[rec.op]}]"
        counts[rec.op] += 1
        if rec.op == OP_HEADER:
            fields.append(Field(f"{name}.length", rec.at + 1, "Q"))
            continue
        fields += record_fields(data, rec, name)
    _, _, at = footer(data)
    fields += [
        Field("footer.summary_start", at + 9, "Q"),
        Field("footer.summary_offset_start", at + 17, "Q"),
    ]
    return fields


def hostile_values(f: Field, size: int) -> list[int]:
    """Values worth forging into a field of width ``f.fmt`` in a file of ``size`` bytes."""
    top = (1 << (8 * _FORMATS[f.fmt])) - 1
    values = {0, 1, top, top >> 1, (top >> 1) + 1}
    if f.fmt in ("I", "Q"):
        values |= {size - 1, size, size + 1, 2 * size, 1 << 31, (1 << 32) - 1}
    if f.fmt == "Q":
        values |= {1 << 40, 1 << 62, (1 << 63) - 1}
    return sorted(v for v in values if 0 <= v <= top)


# --------------------------------------------------------------------------- chunk rewriting


def chunk_records(data: bytes, rec: Record) -> tuple[str, bytes]:
    """``(compression, uncompressed records)`` of the Chunk record ``rec``."""
    b = rec.body
    (n,) = struct.unpack_from("<I", data, b + 28)
    compression = data[b + 32 : b + 32 + n].decode()
    k = b + 32 + n
    (size,) = struct.unpack_from("<Q", data, k)
    blob = data[k + 8 : k + 8 + size]
    if compression == "zstd":
        return compression, zstandard.ZstdDecompressor().decompress(blob)
    return compression, bytes(blob)


def _chunk_record(data: bytes, rec: Record, records: bytes) -> bytes:
    """The Chunk record ``rec`` rebuilt around new uncompressed ``records`` (zstd)."""
    b = rec.body
    t0, t1 = struct.unpack_from("<QQ", data, b)
    blob = zstandard.ZstdCompressor().compress(records)
    body = struct.pack("<QQQI", t0, t1, len(records), zlib.crc32(records))
    body += struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(blob)) + blob
    return bytes([OP_CHUNK]) + struct.pack("<Q", len(body)) + body


def relayout(data: bytes, replace: dict[int, bytes]) -> bytes:
    """The file with data-section records replaced (``replace``: record offset -> new record
    bytes), every offset and size that points at the data section updated, CRCs recomputed.

    The summary keeps its records and their lengths; only fixed-width fields change in it.
    """
    records = data_records(data)
    moved: dict[int, int] = {}
    sizes: dict[int, int] = {}
    out = bytearray(data[: len(MAGIC)])
    for rec in records:
        moved[rec.at] = len(out)
        chunk = replace.get(rec.at, data[rec.at : rec.end])
        sizes[rec.at] = len(chunk)
        out += chunk
    old_start, old_offsets, old_footer = footer(data)
    delta = len(out) - old_start
    summary = bytearray(data[old_start:old_footer])
    for rec in walk(data, old_start, old_footer):
        b = rec.body - old_start
        if rec.op == OP_CHUNK_INDEX:
            (start,) = struct.unpack_from("<Q", summary, b + 16)
            (n,) = struct.unpack_from("<I", summary, b + 32)
            struct.pack_into("<Q", summary, b + 16, moved[start])
            struct.pack_into("<Q", summary, b + 24, sizes[start])
            for i in range(n // 10):
                (offset,) = struct.unpack_from("<Q", summary, b + 38 + 10 * i)
                struct.pack_into("<Q", summary, b + 38 + 10 * i, moved[offset])
            k = b + 36 + n
            (n_c,) = struct.unpack_from("<I", summary, k + 8)
            k_sizes = k + 12 + n_c
            new_chunk = replace.get(start)
            if new_chunk is not None:
                nb = 9
                (size,) = struct.unpack_from("<Q", new_chunk, nb + 16)
                (m,) = struct.unpack_from("<I", new_chunk, nb + 28)
                (compressed,) = struct.unpack_from("<Q", new_chunk, nb + 32 + m)
                struct.pack_into("<QQ", summary, k_sizes, compressed, size)
        elif rec.op == OP_METADATA_INDEX:
            (offset,) = struct.unpack_from("<Q", summary, b)
            struct.pack_into("<QQ", summary, b, moved[offset], sizes[offset])
        elif rec.op == OP_SUMMARY_OFFSET:
            (start,) = struct.unpack_from("<Q", summary, b + 1)
            struct.pack_into("<Q", summary, b + 1, start + delta)
    out += summary
    tail = bytearray(data[old_footer:])
    struct.pack_into("<QQ", tail, 9, old_start + delta, old_offsets + delta)
    out += tail
    return fix_crcs(out)


def metadata_record(name: str, values: dict[str, str]) -> bytes:
    """A Metadata record (to put in a file with :func:`relayout`)."""

    def text(s: str) -> bytes:
        raw = s.encode()
        return struct.pack("<I", len(raw)) + raw

    pairs = b"".join(text(k) + text(v) for k, v in values.items())
    body = text(name) + struct.pack("<I", len(pairs)) + pairs
    return bytes([OP_METADATA]) + struct.pack("<Q", len(body)) + body


def _metadata(data: bytes) -> tuple[Record, str, dict[str, str]]:
    rec = next(r for r in data_records(data) if r.op == OP_METADATA)
    (n,) = struct.unpack_from("<I", data, rec.body)
    name = data[rec.body + 4 : rec.body + 4 + n].decode()
    k = rec.body + 4 + n
    (size,) = struct.unpack_from("<I", data, k)
    values: dict[str, str] = {}
    at, stop = k + 4, k + 4 + size
    while at < stop:
        parts = []
        for _ in range(2):
            (m,) = struct.unpack_from("<I", data, at)
            parts.append(data[at + 4 : at + 4 + m].decode())
            at += 4 + m
        values[parts[0]] = parts[1]
    return rec, name, values


def read_metadata_values(data: bytes) -> dict[str, str]:
    """The values of the file's (first) metadata record."""
    return _metadata(data)[2]


def rewrite_metadata(data: bytes, fn: Callable[[dict[str, str]], dict[str, str]]) -> bytes:
    """The file with its ``episode`` metadata record's values passed through ``fn`` (laid out
    again, every CRC recomputed)."""
    rec, name, values = _metadata(data)
    return relayout(data, {rec.at: metadata_record(name, fn(values))})


def rewrite_chunk(data: bytes, k: int, fn: Callable[[bytearray], bytes | bytearray]) -> bytes:
    """The file with the uncompressed records of its ``k``-th chunk passed through ``fn``
    (recompressed, chunk CRC and sizes updated, the file laid out again)."""
    chunks = [r for r in data_records(data) if r.op == OP_CHUNK]
    rec = chunks[k]
    _, records = chunk_records(data, rec)
    new = bytes(fn(bytearray(records)))
    return relayout(data, {rec.at: _chunk_record(data, rec, new)})


def message_fields(records: bytes) -> list[Field]:
    """Integer fields of the Message (and other) records inside uncompressed chunk records."""
    fields = []
    for i, rec in enumerate(walk(records, 0, len(records))):
        fields.append(Field(f"record[{i}].length", rec.at + 1, "Q"))
        if rec.op == OP_MESSAGE:
            fields += [
                Field(f"message[{i}].channel", rec.body, "H"),
                Field(f"message[{i}].sequence", rec.body + 2, "I"),
                Field(f"message[{i}].log_time", rec.body + 6, "Q"),
            ]
    return fields


# --------------------------------------------------------------------------- byte mutators


def mutate_bytes(rng: np.random.Generator, data: bytes) -> tuple[str, bytes]:
    """One random damage of a whole file: ``(what, damaged bytes)``; never the original."""
    n = len(data)
    kind = str(rng.choice(["flip", "flips", "truncate", "zero_run", "splice", "duplicate", "drop"]))
    out = bytearray(data)
    if kind == "flip":
        at = int(rng.integers(n))
        out[at] ^= 1 << int(rng.integers(8))
    elif kind == "flips":
        for at in rng.integers(n, size=int(rng.integers(2, 32))):
            out[int(at)] ^= int(rng.integers(1, 256))
    elif kind == "truncate":
        out = out[: int(rng.integers(n))]
    elif kind == "zero_run":
        at, k = int(rng.integers(n)), int(rng.integers(1, 4096))
        out[at : at + k] = bytes(len(out[at : at + k]))
    elif kind == "splice":  # a block copied over another place
        a, b, k = int(rng.integers(n)), int(rng.integers(n)), int(rng.integers(1, 2048))
        block = data[a : a + k]
        out[b : b + len(block)] = block
    elif kind == "duplicate":  # a block inserted twice
        a, k = int(rng.integers(n)), int(rng.integers(1, 2048))
        out[a:a] = data[a : a + k]
    else:  # a block removed
        a, k = int(rng.integers(n)), int(rng.integers(1, 2048))
        del out[a : a + k]
    if bytes(out) == data:
        out = out[:-1]
    return kind, bytes(out)


# --------------------------------------------------------------------------- manifests


def hostile_manifests(rng: np.random.Generator, text: str, n: int) -> Iterator[tuple[str, bytes]]:
    """``n`` mutations of manifest JSON ``text``: ``(what, manifest bytes)``."""
    for _ in range(n):
        doc = json.loads(text)
        entries = doc["files"]
        e = entries[int(rng.integers(len(entries)))] if entries else {}
        kind = str(
            rng.choice(
                [
                    "path",
                    "bytes",
                    "sha256",
                    "split",
                    "subset",
                    "duplicate",
                    "collide_part",
                    "self",
                    "top",
                    "version",
                    "truncate",
                    "garbage",
                    "deep",
                ]
            )
        )
        if kind == "path":
            e["path"] = str(rng.choice(_HOSTILE_PATHS))
        elif kind == "bytes":
            e["bytes"] = _hostile_scalar(rng, int_like=True)
        elif kind == "sha256":
            e["sha256"] = _hostile_scalar(rng, int_like=False)
        elif kind in ("split", "subset"):
            e[kind] = _hostile_scalar(rng, int_like=False)
        elif kind == "duplicate" and entries:
            entries.append(dict(e))
        elif kind == "collide_part" and entries:
            twin = dict(e)
            twin["path"] = e["path"] + str(rng.choice([".part", ".tmp", ".partial", "~"]))
            entries.append(twin)
        elif kind == "self" and entries:
            twin = dict(e)
            twin["path"] = str(rng.choice(["manifest.json", "MANIFEST.json", ".build.lock"]))
            entries.append(twin)
        elif kind == "top":
            key = str(rng.choice(["files", "format_version", "config", "generator_version"]))
            doc[key] = _hostile_scalar(rng, int_like=bool(rng.integers(2)))
        elif kind == "version":
            doc["format_version"] = [1, 3, "2", 2.0, None, True][int(rng.integers(6))]
        elif kind == "deep":
            e["split"] = "__DEEP__"  # replaced in the text: json.dumps cannot nest that deep
        if kind == "deep":
            k = int(rng.integers(100, 200_000))
            yield kind, json.dumps(doc).replace('"__DEEP__"', "[" * k + "]" * k).encode()
        elif kind == "truncate":
            raw = json.dumps(doc).encode()
            yield kind, raw[: int(rng.integers(len(raw)))]
        elif kind == "garbage":
            yield kind, bytes(rng.integers(0, 256, size=int(rng.integers(1, 512)), dtype=np.uint8))
        else:
            yield kind, json.dumps(doc).encode()


_HOSTILE_PATHS = [
    "../x.mcap",
    "/etc/passwd",
    "train/../../x",
    "a\\b.mcap",
    "",
    ".",
    "train/",
    "train//x.mcap",
    ".hidden/x.mcap",
    "train/.x.mcap",
    "C:/x.mcap",
    "train/x\x00.mcap",
    "train/ x.mcap",
    "manifest.json",
    "x" * 5000,
    "train/" + "a/" * 300 + "x.mcap",
    "tr\u0430in/x.mcap",
]


def _hostile_scalar(rng: np.random.Generator, *, int_like: bool) -> Any:
    choices: list[Any] = [
        None,
        True,
        False,
        [],
        ["x"],
        {"a": 1},
        "",
        "x" * 10_000,
        -1,
        2**64,
        1e308,
        1.5,
        "12",
        "train",
        "0" * 64,
        "G" * 64,
    ]
    if int_like:
        choices += [0, 10**30, -(2**63)]
    return choices[int(rng.integers(len(choices)))]


# --------------------------------------------------------------------------- STL formulas

_ATOMS = ("agent in A", "agent in B", "v in C", "robot in D")
_AND = (" and ", " & ", " && ", " ∧ ", " AND ")
_OR = (" or ", " | ", " || ", " ∨ ", " Or ")


def random_formula(rng: np.random.Generator, depth: int = 0, temporal: bool = True) -> str:
    """A formula of the fragment drawn from its grammar (bounds within 0..80)."""
    r = rng.random()
    if depth > 3 or r < 0.3:
        return str(rng.choice(_ATOMS))
    if temporal and r < 0.6:
        a = int(rng.integers(0, 60))
        b = int(rng.integers(a, 81))
        op = str(rng.choice(["F", "G", "eventually", "always"]))
        return f"{op}[{a},{b}]({random_formula(rng, depth + 1, temporal=False)})"
    join = str(rng.choice(_AND if r < 0.8 else _OR))
    parts = [random_formula(rng, depth + 1, temporal) for _ in range(int(rng.integers(2, 4)))]
    return "(" + join.join(parts) + ")"


_TOKENS = [
    "(",
    ")",
    "[",
    "]",
    ",",
    " and ",
    " or ",
    " not ",
    "!",
    "->",
    " U ",
    "F",
    "G",
    "agent in A",
    " in ",
    "Z",
    "until",
    "0",
    "80",
    "81",
    "-1",
    "1.5",
    "1e3",
    "٣",
    "１",
    "\u0663\u0660",
    "99999999999999999999",
    "F[0,1](",
    "G[1,0](agent in B)",
    "¬",
    "∧",
    "∨",
    "\x00",
    "\ud7ff",
    "ª",
    "agent in and",
    "agent in ﬁ",
]


def mutate_formula(rng: np.random.Generator, text: str) -> tuple[str, str]:
    """A grammar-aware mutation of ``text``: ``(what, mutated text)``."""
    kind = str(
        rng.choice(
            [
                "insert",
                "delete",
                "replace",
                "swap_bound",
                "nest",
                "deep_parens",
                "many_atoms",
                "long_bound",
                "unicode_digits",
                "unknown_region",
                "duplicate",
            ]
        )
    )
    n = len(text)
    if kind == "insert":
        at = int(rng.integers(n + 1))
        return kind, text[:at] + str(rng.choice(_TOKENS)) + text[at:]
    if kind == "delete" and n:
        a = int(rng.integers(n))
        return kind, text[:a] + text[a + int(rng.integers(1, 8)) :]
    if kind == "replace" and n:
        a = int(rng.integers(n))
        return kind, text[:a] + str(rng.choice(_TOKENS)) + text[a + 1 :]
    if kind == "swap_bound":
        return kind, text.replace("[", "[" + str(rng.integers(-5, 200)) + ",", 1)
    if kind == "nest":
        return kind, f"F[0,5]({text})"
    if kind == "deep_parens":
        k = int(rng.integers(50, 1000))
        return kind, "(" * k + text + ")" * k
    if kind == "many_atoms":
        k = int(rng.integers(100, 2000))
        return kind, " and ".join(["agent in A"] * k)
    if kind == "long_bound":
        digits = "9" * int(rng.integers(10, 6000))
        return kind, f"F[0,{digits}](agent in A)"
    if kind == "unicode_digits":
        digits = str(rng.choice(["٣", "١٥", "１５", "۳", "५", "๓"]))
        return kind, f"F[0,{digits}](agent in A)"
    if kind == "unknown_region":
        region = str(rng.choice(["E", "Zone", "ª", "ﬁ", "µ", "x·y", "Ⅻ"]))
        return kind, f"F[0,5](agent in {region})"
    return "duplicate", f"{text} and {text}"


@dataclass
class Tally:
    """How the inputs of one fuzz family ended."""

    tried: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)  # "error: Type", "ok", "OTHER: ..."
    examples: dict[str, str] = field(default_factory=dict)  # first input of each outcome

    def add(self, outcome: str, example: str = "") -> None:
        self.tried += 1
        self.outcomes[outcome] += 1
        self.examples.setdefault(outcome, example)

    @property
    def others(self) -> int:
        """Inputs that ended in anything but a project error or a correct result."""
        return sum(n for k, n in self.outcomes.items() if k.startswith("OTHER"))


def write_padded(path: Any, episode: Any, pads: dict[int, int]) -> None:
    """Write ``episode`` to ``path`` with stream frame ``k`` (its position in
    ``episode.stream``) padded with ``pads[k]`` zero bytes after its image: a file that every
    checksum passes, whose images the writer's own limits would refuse (lifted for the write).
    Zeros compress to almost nothing, so a small file declares large frames."""
    import dataclasses

    from schemas import episode_model
    from schemas.episode import StreamFrame, write_episode

    limits = (episode_model.MAX_IMAGE_BYTES, episode_model.MAX_FILE_IMAGE_BYTES)
    episode_model.MAX_IMAGE_BYTES = episode_model.MAX_FILE_IMAGE_BYTES = 1 << 40
    try:
        stream = [
            StreamFrame(f.t, f.camera, f.data + bytes(pads.get(k, 0)), f.format)
            for k, f in enumerate(episode.stream)
        ]
        write_episode(path, dataclasses.replace(episode, stream=stream))
    finally:
        episode_model.MAX_IMAGE_BYTES, episode_model.MAX_FILE_IMAGE_BYTES = limits
