"""schemas.mcap_index against mcap's own reader, on real episode files, intact and damaged."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import SeekingReader
from zstandard import ZstdError

from schemas import mcap_index
from schemas.episode import (
    METADATA_NAME,
    CorruptEpisodeError,
    read_episode,
    read_metadata,
    write_episode,
)
from tests.helpers import fuzz_kit

FORMAT2 = Path(__file__).resolve().parents[1] / "data" / "format2"

Message = tuple[str, int, bytes]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The format-2 test files as stored, and each written again in the current format."""
    out = tmp_path_factory.mktemp("index")
    paths = sorted(FORMAT2.glob("*/*.mcap"))
    assert paths
    rewritten = []
    for p in paths:
        again = out / p.name
        write_episode(again, read_episode(p))
        rewritten.append(again)
    return [*paths, *rewritten]


def _summary(path: Path) -> mcap_index.SummaryIndex:
    with open(path, "rb") as f:
        return mcap_index.read_summary_index(f, METADATA_NAME)


def _chunks(path: Path, summary: mcap_index.SummaryIndex) -> list[tuple[bytes, memoryview]]:
    """``(chunk and message index bytes, decompressed records)`` of every chunk."""
    out = []
    with open(path, "rb") as f:
        for ci in summary.chunks:
            f.seek(ci.chunk_start_offset)
            blob = f.read(ci.chunk_length + ci.message_index_length)
            out.append((blob, mcap_index.chunk_records(blob, ci)))
    return out


def _mcap_messages(path: Path, *, log_time_order: bool) -> list[Message]:
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        return [
            (channel.topic, m.log_time, bytes(m.data))
            for _, channel, m in reader.iter_messages(log_time_order=log_time_order)
        ]


def test_summary_is_what_mcap_reads(files: list[Path]) -> None:
    for path in files:
        summary = _summary(path)
        with open(path, "rb") as f:
            theirs = SeekingReader(f).get_summary()
        assert theirs is not None
        assert list(summary.chunks) == theirs.chunk_indexes
        assert summary.channels == {c.topic: c.id for c in theirs.channels.values()}
        assert summary.channel_schemas == {
            c.id: (c.topic, theirs.schemas[c.schema_id].name) for c in theirs.channels.values()
        }
        assert [m for m in summary.metadata] == [read_metadata(path)]
        assert summary.size == path.stat().st_size


def test_chunk_records_give_the_messages_mcap_gives_in_file_order(files: list[Path]) -> None:
    for path in files:
        summary = _summary(path)
        topics = {cid: topic for topic, cid in summary.channels.items()}
        ours = [
            (topics[cid], log_time, bytes(data))
            for _, records in _chunks(path, summary)
            for cid, log_time, _, data in mcap_index.chunk_messages(records, "chunk")
        ]
        assert ours == _mcap_messages(path, log_time_order=False), path


def test_message_indexes_find_every_message_in_log_time_order(files: list[Path]) -> None:
    for path in files:
        summary = _summary(path)
        topics = {cid: topic for topic, cid in summary.channels.items()}
        found = []
        for ci, (blob, records) in zip(summary.chunks, _chunks(path, summary), strict=True):
            listed = {at for _, _, at, _ in mcap_index.chunk_messages(records, "chunk")}
            indexed = set()
            for cid, offset in ci.message_index_offsets.items():
                at_index = offset - ci.chunk_start_offset
                for log_time, at in mcap_index.message_index(blob, at_index, cid, len(records)):
                    channel, stored_time, data = mcap_index.message_at(records, at)
                    assert (channel, stored_time) == (cid, log_time)
                    found.append((log_time, ci.chunk_start_offset, at, topics[cid], bytes(data)))
                    indexed.add(at)
            assert indexed == listed  # the indexes list every message of the chunk
        found.sort()
        ours = [(topic, log_time, data) for log_time, _, _, topic, data in found]
        assert ours == _mcap_messages(path, log_time_order=True), path


def test_read_messages_gives_mcap_iter_messages(files: list[Path]) -> None:
    for path in files:
        summary = _summary(path)
        topics = {cid: topic for cid, (topic, _) in summary.channel_schemas.items()}
        with open(path, "rb") as f:
            every = mcap_index.read_messages(f, summary.chunks, lambda ci, cid, t: True)
            static = mcap_index.read_messages(f, summary.chunks, lambda ci, cid, t: t < 1)
        ours = [(topics[cid], t, bytes(data)) for cid, t, data in every]
        assert ours == _mcap_messages(path, log_time_order=True), path
        assert [(topics[c], t, bytes(d)) for c, t, d in static] == [m for m in ours if m[1] < 1]


def test_a_whole_file_check_passes_intact_files(files: list[Path]) -> None:
    for path in files:
        summary = _summary(path)
        data = path.read_bytes()
        mcap_index.check_indexes(data, summary.chunks, summary.data_end)


def _corrupt(tmp_path: Path, src: Path, data: bytes) -> Path:
    path = tmp_path / src.name
    path.write_bytes(data)
    return path


def test_truncated_files_are_refused(tmp_path: Path, files: list[Path]) -> None:
    src = files[-1]
    data = src.read_bytes()
    for keep in (0, 7, 100, len(data) // 2, len(data) - 30, len(data) - 1):
        path = _corrupt(tmp_path, src, data[:keep])
        with pytest.raises(ValueError):
            _summary(path)
        with pytest.raises(CorruptEpisodeError, match=src.name):
            read_episode(path)


def test_a_flipped_byte_inside_a_chunk_is_refused(tmp_path: Path, files: list[Path]) -> None:
    src = files[-1]
    data = src.read_bytes()
    summary = _summary(src)
    for ci in summary.chunks:
        head = mcap_index.chunk_header_size(ci.compression)
        for spot in (head + 20, ci.chunk_length // 2, ci.chunk_length - 1):
            damaged = bytearray(data)
            damaged[ci.chunk_start_offset + spot] ^= 0x55
            blob = bytes(damaged[ci.chunk_start_offset : ci.chunk_start_offset + ci.chunk_length])
            # zstd may find the damage itself; else the decompressed size or the CRC is wrong
            with pytest.raises((ValueError, ZstdError)):
                mcap_index.chunk_records(blob, ci)
            with pytest.raises(CorruptEpisodeError, match="CRC"):
                read_episode(_corrupt(tmp_path, src, bytes(damaged)))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("chunk_index[0].chunk_start_offset", 3, "chunk start out of range"),
        ("chunk_index[1].chunk_start_offset", 1 << 40, "chunk start out of range"),
        ("chunk_index[0].chunk_length", 1 << 62, "chunk length"),
        ("chunk_index[0].uncompressed_size", 1 << 40, "uncompressed bytes"),
        ("chunk_index[0].message_index_offsets[0].offset", 12, "lies outside its message index"),
        ("metadata_index[0].offset", 1 << 50, "metadata index points outside"),
        ("footer.summary_start", 1 << 40, "summary offset"),
    ],
)
def test_forged_offsets_are_refused(
    tmp_path: Path, files: list[Path], field: str, value: int, message: str
) -> None:
    src = files[-1]
    data = src.read_bytes()
    forged = fuzz_kit.forge(data, fuzz_kit.field_named(data, field), value)  # CRCs redone
    path = _corrupt(tmp_path, src, forged)
    with pytest.raises(ValueError, match=message):
        _summary(path)
    with pytest.raises(CorruptEpisodeError, match=message):
        read_metadata(path)


def test_a_message_index_that_points_elsewhere_is_refused(files: list[Path]) -> None:
    src = files[-1]
    summary = _summary(src)
    (blob, records), ci = _chunks(src, summary)[0], summary.chunks[0]
    cid, offset = next(iter(ci.message_index_offsets.items()))
    at_index = offset - ci.chunk_start_offset
    with pytest.raises(ValueError, match="bad message index record"):
        mcap_index.message_index(blob, at_index, cid + 1, len(records))
    with pytest.raises(ValueError, match="lies outside"):
        mcap_index.message_index(blob, len(blob), cid, len(records))
    with pytest.raises(ValueError, match="points outside its chunk"):
        mcap_index.message_index(blob, at_index, cid, 8)
    first = mcap_index.message_index(blob, at_index, cid, len(records))[0][1]
    with pytest.raises(ValueError, match="no message record"):
        mcap_index.message_at(records, first + 1)
    with pytest.raises(ValueError, match="no message record"):
        mcap_index.message_at(records, len(records) - 3)


def test_a_chunk_header_that_disagrees_with_its_index_is_refused(files: list[Path]) -> None:
    src = files[-1]
    summary = _summary(src)
    blob, _ = _chunks(src, summary)[0]
    ci = summary.chunks[0]
    with pytest.raises(EOFError, match="truncated"):
        mcap_index.chunk_records(blob[: ci.chunk_length - 1], ci)
    wrong_size = bytearray(blob)
    struct.pack_into("<Q", wrong_size, 25, ci.uncompressed_size + 1)
    with pytest.raises(ValueError, match="does not point at a chunk"):
        mcap_index.chunk_records(bytes(wrong_size), ci)


def test_records_decompress_into_a_given_buffer(files: list[Path]) -> None:
    src = files[-1]
    summary = _summary(src)
    blob, records = _chunks(src, summary)[0]
    ci = summary.chunks[0]
    buffers: list[bytearray] = []

    def into(n: int) -> bytearray:
        buffers.append(bytearray(n + 16))
        return buffers[-1]

    again = mcap_index.chunk_records(blob, ci, into)
    assert bytes(again) == bytes(records)
    assert len(buffers) == (ci.compression == "zstd")
