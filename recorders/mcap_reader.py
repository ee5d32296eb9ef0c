"""Read a GAPS recording back into the events that `gaps.train` emitted.

Reads the file front to back with CRC checks, so it works on a complete file and on one cut
short by a crash (no summary, no footer): every record before the cut is used, and an
iteration counts only when all of its messages were read. A file is cut only where its damage
is at its end (its last record is incomplete); damage before the end (a failed CRC, a record
whose type or length contradicts the file) is an error naming what and where (`iter_records`). Nothing is unpickled or evaluated;
arrays are validated before they are allocated (`recorders.schema.decode_array`).
"""

from __future__ import annotations

import io
import os
import stat
import struct
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import zstandard
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
                          MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.stream_reader import CRCValidationError

from gaps.events import Event, IterationDone, RunStarted

from . import codec
from .schema import (CLASSES, ITERATION_TOPICS, PACKAGE, REQUIRED_ITERATION_TOPICS, TOPICS, WALL_CLOCK_TOPIC, FormatError,
                     log_time, record_identity)

MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 1 << 31  # refuse records above 2 GiB instead of allocating them
MAX_CHUNK_BYTES = 1 << 28  # one iteration per chunk: an Ant-size iteration is ~6 MB uncompressed
MAX_COMPRESSION_RATIO = 200  # our data compresses by 1.1-3x; far more is a decompression bomb
MAX_ZSTD_WINDOW = 1 << 23  # zstd level 3 (our writer) uses windows of at most 2 MiB; refuse frames needing more


class RecordingError(ValueError):
    """The file cannot be read as a GAPS recording; the message is one line for the user."""


@dataclass
class Recording:
    path: Path
    events: list[Event] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    wall_clock: list[tuple[str, int, int, float]] = field(default_factory=list)  # (event, iteration, unix ns, elapsed s)
    complete: bool = False  # the footer was reached
    problem: str = ""  # why reading stopped before the footer
    # /split/batch: batches of earlier iterations that a pooled search used, by the iteration that drew them
    search_batches: dict = field(default_factory=dict)

    def of(self, kind: type) -> list:
        return [e for e in self.events if isinstance(e, kind)]

    @property
    def iterations(self) -> list[IterationDone]:
        return self.of(IterationDone)

    @property
    def identity(self) -> str:
        """Which record this is (`schema.record_identity`); "" for a record without its start time."""
        start = next((ns for event, _, ns, _ in self.wall_clock if event == "start"), None)
        return record_identity(start) if start is not None else ""


def open_mcap(path: Path):
    """The file at `path`, validated as every reader of a record needs it: a regular file (never
    blocks on a FIFO), the MCAP magic, and -- when the file has a footer -- the footer and the
    CRC of the summary section. Raises RecordingError with one line for the user."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a directory" if stat.S_ISDIR(st.st_mode) else ("a FIFO" if stat.S_ISFIFO(st.st_mode)
                                                                  else "not a regular file")
            raise RecordingError(f"{path}: {kind}; a recording is a regular .mcap file")
        if hasattr(os, "O_NONBLOCK"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    stream = os.fdopen(fd, "rb")
    try:
        if stream.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        _check_footer(path, stream, st.st_size)
    except BaseException:
        stream.close()
        raise
    stream.seek(0)
    return stream


def _decompress(chunk: Chunk, where: str) -> bytes:
    """The chunk's records, inflated with a hard bound: decompression stops one byte past the
    declared size, so a crafted chunk costs at most that (itself bounded) and is refused."""
    size = chunk.uncompressed_size
    try:
        if chunk.compression == "zstd":
            decompressor = zstandard.ZstdDecompressor(max_window_size=MAX_ZSTD_WINDOW)
            with decompressor.stream_reader(chunk.data) as reader:
                data = reader.read(size + 1)
        elif chunk.compression == "lz4":
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise FormatError(f"{where}: unknown chunk compression {chunk.compression[:20]!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError, MemoryError) as e:  # RuntimeError: lz4's decoder
        if isinstance(e, FormatError):
            raise
        raise FormatError(f"{where}: damaged (it cannot be decompressed: {type(e).__name__})") from None
    if len(data) != size:
        got = "more" if len(data) > size else str(len(data))
        raise FormatError(f"{where}: chunk inflates to {got} bytes but declares {size}")
    crc = zlib.crc32(data)
    if crc != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    return data


def _chunk_records(chunk: Chunk, where: str) -> list:
    """The records of a chunk, CRC-checked; sizes are checked before anything is decompressed.

    Our writer always stores chunk CRCs, so a chunk without one is refused too: a zero CRC
    would silently turn the check off.
    """
    return _chunk_contents(chunk, where)[0]


def _chunk_contents(chunk: Chunk, where: str) -> tuple[list, dict[int, list[tuple[int, int]]]]:
    """`_chunk_records`, and the message index the chunk's messages imply (channel -> [(log time,
    offset in the uncompressed chunk)]), which the MessageIndex records after it must repeat."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise FormatError(f"{where}: chunk declares {chunk.uncompressed_size} bytes uncompressed "
                          f"(limit {MAX_CHUNK_BYTES})")
    if chunk.compression and chunk.uncompressed_size > MAX_COMPRESSION_RATIO * max(len(chunk.data), 1) + (1 << 20):
        raise FormatError(f"{where}: chunk claims a compression ratio above {MAX_COMPRESSION_RATIO}")
    if chunk.uncompressed_crc == 0:
        raise FormatError(f"{where}: chunk without CRC")
    data = _decompress(chunk, where)
    stream, records, index = ReadDataStream(io.BytesIO(data)), [], {}
    try:
        while stream.count < len(data):
            at = stream.count
            opcode, length = stream.read1(), stream.read8()
            if opcode == Opcode.CHANNEL:
                records.append(Channel.read(stream))
            elif opcode == Opcode.MESSAGE:
                message = Message.read(stream, length)
                records.append(message)
                index.setdefault(message.channel_id, []).append((message.log_time, at))
            elif opcode == Opcode.SCHEMA:
                records.append(Schema.read(stream))
            else:
                stream.read(length)  # a record type this reader does not use
    except (EndOfFile, struct.error, UnicodeDecodeError) as e:
        raise FormatError(f"{where}: malformed records inside the chunk ({type(e).__name__})") from None
    return records, index


class RecordCut(EndOfFile):
    """The file ends inside its last record, or after a whole record but before the footer: what
    a crash, kill -9 or a full disk leaves. Every record before it was read and is intact."""


class DamagedRecord(FormatError):
    """Damage before the end of the file (a failed CRC, a record whose length, type or contents
    contradict the file): the file is not merely cut short. The message says what and where."""


_RECORD_TYPES = {
    Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.MESSAGE: Message, Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.STATISTICS: Statistics,
    Opcode.METADATA: Metadata, Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.DATA_END: DataEnd,
}
_DATA_SECTION = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX,
                 Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END}
_SUMMARY_SECTION = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.STATISTICS,
                    Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.FOOTER}
_FIXED_LENGTH = {Opcode.DATA_END: 4, Opcode.FOOTER: 20}
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression name length


class _ExactStream(ReadDataStream):
    """mcap's ReadDataStream returns short reads silently; a record parsed from its own bytes
    must never run short."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _name(opcode: int) -> str:
    return _RECORD_TYPES[opcode].__name__ if opcode in _RECORD_TYPES else f"unknown record type 0x{opcode:02x}"


def _parse(opcode: int, body: bytes, where: str):
    if opcode == Opcode.MESSAGE_INDEX:  # (one per channel and chunk: parsed at once, not entry by entry)
        if len(body) < 6 or (len(body) - 6) % 16 or struct.unpack_from("<I", body, 2)[0] != len(body) - 6:
            raise DamagedRecord(f"{where}: its contents do not fit its length")
        entries = struct.unpack_from(f"<{(len(body) - 6) // 8}Q", body, 6)
        return MessageIndex(struct.unpack_from("<H", body)[0], list(zip(entries[::2], entries[1::2])))
    stream = _ExactStream(io.BytesIO(body))
    try:
        kind = _RECORD_TYPES[opcode]
        record = kind.read(stream, len(body)) if opcode == Opcode.MESSAGE else kind.read(stream)
    except UnicodeDecodeError:
        raise DamagedRecord(f"{where}: a text field that is not UTF-8") from None
    except (McapError, struct.error, ValueError, OverflowError, MemoryError) as e:
        raise DamagedRecord(f"{where}: its contents do not fit its length ({type(e).__name__})") from None
    if stream.count != len(body):
        raise DamagedRecord(f"{where}: its length says {len(body)} bytes, its contents take {stream.count}")
    return record


def _check_cut_record(opcode: int, length: int, head: bytes, where: str) -> None:
    """The record at `where` claims `length` bytes and the file ends first: a record cut by a
    crash, unless the part that is there contradicts its length (a damaged length field)."""
    if opcode in _FIXED_LENGTH and length != _FIXED_LENGTH[opcode]:
        raise DamagedRecord(f"{where}: its length field says {length} bytes (a {_name(opcode)} has "
                            f"{_FIXED_LENGTH[opcode]})")
    def contradicts(expected: int) -> typing.NoReturn:
        raise DamagedRecord(f"{where}: its length field says {length} bytes, its contents {expected}")
    if opcode == Opcode.CHUNK and len(head) >= _CHUNK_HEAD.size:
        start, end, size, _, name_length = _CHUNK_HEAD.unpack_from(head)
        if name_length > 16 or size > MAX_CHUNK_BYTES or start > end:
            raise DamagedRecord(f"{where}: its head is damaged")
        at = _CHUNK_HEAD.size + name_length
        if len(head) >= at and head[_CHUNK_HEAD.size:at] not in (b"", b"zstd", b"lz4"):
            raise DamagedRecord(f"{where}: unknown compression {head[_CHUNK_HEAD.size:at][:16]!r}")
        if len(head) >= at + 8:
            expected = at + 8 + struct.unpack_from("<Q", head, at)[0]
            if expected != length:
                contradicts(expected)
    elif opcode == Opcode.MESSAGE_INDEX and len(head) >= 6:
        records_length = struct.unpack_from("<I", head, 2)[0]
        if records_length % 16 or 6 + records_length != length:
            contradicts(6 + records_length)
    elif opcode == Opcode.METADATA and len(head) >= 4:
        name_length = struct.unpack_from("<I", head)[0]
        if 8 + name_length > length:
            contradicts(8 + name_length)
        if len(head) >= 8 + name_length:
            expected = 8 + name_length + struct.unpack_from("<I", head, 4 + name_length)[0]
            if expected != length:
                contradicts(expected)


def iter_records(stream):
    """Every record of the stream in file order, chunks opened (CRC-checked) in place.

    Reads strictly, so that damage is never taken for a cut: a record must parse to exactly its
    length, be of a type and in a section where MCAP puts it, and a chunk's message index must
    be the one its messages imply; the CRCs of every chunk and of the data section are checked.
    A file that ends inside its last record (or without a footer) raises `RecordCut` after the
    records before it -- unless the part of the last record that is there contradicts its
    length; anything else wrong raises `DamagedRecord`, naming what and where."""
    size = os.fstat(stream.fileno()).st_size
    stream.seek(0)
    magic = stream.read(len(MAGIC))
    if magic != MAGIC:
        raise DamagedRecord("not an MCAP file (no magic at its start)")
    offset, crc, section = len(MAGIC), zlib.crc32(magic), "start"
    chunk_index: dict[int, list] = {}  # the message index the last chunk implies, per channel not yet seen
    chunk_at = 0
    while True:
        left = size - offset
        where = f"the record at offset {offset}"
        if left == 0:
            raise RecordCut(f"the file ends at offset {offset} without a footer")
        head = stream.read(min(9, left))
        opcode = head[0]
        where = f"the {_name(opcode)} record at offset {offset}"
        if opcode not in _RECORD_TYPES:
            raise DamagedRecord(f"{where}: not an MCAP record (a damaged record type or length before it)")
        allowed = {Opcode.HEADER} if section == "start" else (_DATA_SECTION if section == "data" else _SUMMARY_SECTION)
        if opcode not in allowed:
            raise DamagedRecord(f"{where}: out of place in the {section} section of the file")
        if len(head) < 9:
            raise RecordCut(f"the file ends inside {where}")
        length = struct.unpack_from("<Q", head, 1)[0]
        if length > left - 9:
            _check_cut_record(opcode, length, stream.read(min(left - 9, 1024)), where)
            raise RecordCut(f"the file ends inside {where} ({left - 9} of its {length} bytes)")
        if length > RECORD_SIZE_LIMIT:
            raise DamagedRecord(f"{where}: declares {length} bytes (limit {RECORD_SIZE_LIMIT})")
        body = stream.read(length)
        data_crc = crc  # of every byte before this record (the data section's, at DataEnd)
        if section != "summary":
            crc = zlib.crc32(body, zlib.crc32(head, crc))
        record = _parse(opcode, body, where)
        offset += 9 + length
        section = "data" if section == "start" else section
        if opcode == Opcode.CHUNK:
            try:
                records, chunk_index = _chunk_contents(record, f"the chunk at offset {offset - 9 - length}")
            except CRCValidationError:
                raise DamagedRecord(f"CRC check failed in the chunk at offset {offset - 9 - length} "
                                    "(its data are damaged)") from None
            except FormatError as e:
                raise DamagedRecord(str(e)) from None
            chunk_at = offset - 9 - length
            times = [t for entries in chunk_index.values() for t, _ in entries]
            if times and (record.message_start_time, record.message_end_time) != (min(times), max(times)):
                raise DamagedRecord(f"the chunk at offset {chunk_at}: its head's time range contradicts its messages")
            yield from records
            continue
        if opcode == Opcode.MESSAGE_INDEX:
            expected = chunk_index.pop(record.channel_id, None)
            if expected is None or sorted(record.records) != sorted(expected):
                raise DamagedRecord(f"{where}: does not match the chunk at offset {chunk_at} before it")
        elif opcode == Opcode.DATA_END:
            if record.data_section_crc not in (0, data_crc):
                raise DamagedRecord("CRC check failed over the data section (the chunks check out: the damage is "
                                    "in a message index or metadata record, or in the file's header)")
            section = "summary"
        yield record
        if opcode == Opcode.FOOTER:
            closing = stream.read(len(MAGIC))
            if closing != MAGIC[:len(closing)] or offset + len(closing) < size:
                raise DamagedRecord(f"offset {offset}: the closing magic after the footer is damaged or "
                                    "followed by other bytes")
            if len(closing) < len(MAGIC):
                raise RecordCut(f"the file ends inside its closing magic (offset {offset})")
            return


def _decode(topic: str, data: bytes):
    try:
        return CLASSES[TOPICS[topic]].FromString(data)
    except DecodeError:
        raise FormatError(f"a {topic} message is not valid protobuf") from None


def read_recording(path: str | Path) -> Recording:
    """All events of a recording, in the order they were recorded. Raises RecordingError."""
    path = Path(path)
    with open_mcap(path) as stream:
        rec = Recording(path)
        topics: dict[int, str] = {}
        parts: dict[int, dict[str, object]] = {}
        started: RunStarted | None = None
        footer = False
        try:
            for record in iter_records(stream):
                if isinstance(record, Schema) and record.name.startswith(PACKAGE) and record.encoding != "protobuf":
                    raise RecordingError(f"{path}: schema {record.name} has encoding {record.encoding!r}")
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Metadata):
                    rec.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    footer = True
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    if topic not in TOPICS:
                        continue  # a topic added by a newer minor revision: ignore it
                    started = _dispatch(rec, topic, _decode(topic, record.data), parts, started)
        except RecordCut as e:
            rec.problem = f"cut short after {len(rec.iterations)} complete iterations ({e})"
        except DamagedRecord as e:
            raise RecordingError(f"{path}: damaged after {len(rec.iterations)} complete iterations: {e}") from None
        except FormatError as e:
            raise RecordingError(f"{path}: {e}") from None
        rec.complete = footer and not rec.problem  # footer and closing magic both read
        if started is None:
            raise RecordingError(f"{path}: no /run/started message; not a GAPS recording or cut before it")
        return rec


class IndexedReader:
    """Random access through the MCAP summary: reads only the chunks that hold what is asked.

    Needs a complete file (with summary); `open_indexed` returns None for a file cut short.
    """

    def __init__(self, path: Path, stream, summary) -> None:
        self.path, self._stream, self.summary = path, stream, summary
        self.topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        size = os.fstat(stream.fileno()).st_size
        for ci in summary.chunk_indexes:
            if ci.uncompressed_size > MAX_CHUNK_BYTES or ci.chunk_length > RECORD_SIZE_LIMIT:
                raise RecordingError(f"{path}: chunk at offset {ci.chunk_start_offset} declares an oversized chunk")
            if ci.chunk_start_offset + ci.chunk_length > size:
                raise RecordingError(f"{path}: the index points past the end of the file (chunk at {ci.chunk_start_offset})")

    def close(self) -> None:
        self._stream.close()

    def message_count(self, topic: str) -> int:
        counts = self.summary.statistics.channel_message_counts if self.summary.statistics else {}
        return sum(n for cid, n in counts.items() if self.topics.get(cid) == topic)

    def messages(self, topics: tuple[str, ...], start: int | None = None, end: int | None = None):
        """(topic, decoded message) for `topics` with start <= log_time < end, in file order."""
        wanted = {cid for cid, t in self.topics.items() if t in topics}
        for ci in self.summary.chunk_indexes:
            if start is not None and ci.message_end_time < start or end is not None and ci.message_start_time >= end:
                continue
            if ci.message_index_offsets and not wanted & set(ci.message_index_offsets):
                continue
            self._stream.seek(ci.chunk_start_offset + 1 + 8, io.SEEK_SET)
            try:
                chunk = Chunk.read(ReadDataStream(self._stream))
                records = _chunk_records(chunk, f"chunk at offset {ci.chunk_start_offset}")
            except CRCValidationError:
                raise RecordingError(f"{self.path}: CRC check failed in the chunk at offset {ci.chunk_start_offset}") from None
            except FormatError as e:
                raise RecordingError(f"{self.path}: {e}") from None
            except (EndOfFile, struct.error, McapError, OSError, MemoryError, ValueError) as e:
                raise RecordingError(f"{self.path}: unreadable chunk at offset {ci.chunk_start_offset} "
                                     f"({type(e).__name__})") from None
            for r in records:
                if isinstance(r, Message) and r.channel_id in wanted:
                    if (start is None or r.log_time >= start) and (end is None or r.log_time < end):
                        try:
                            yield self.topics[r.channel_id], _decode(self.topics[r.channel_id], r.data)
                        except FormatError as e:
                            raise RecordingError(f"{self.path}: {e}") from None


def record_state(path: str | Path) -> tuple[str, int, Recording | None]:
    """(identity, complete iterations, the Recording when it had to be read whole) of the record at `path`.

    A complete record answers from its index (the first chunk and the statistics); one cut short
    or still being written is read front to back, and that reading is returned for reuse."""
    index = open_indexed(path)
    if index is not None:
        try:
            n = index.message_count("/iteration/update")
            start = next((m for _, m in index.messages((WALL_CLOCK_TOPIC,), end=log_time(-1) + 1) if m.event == "start"),
                         None)
        finally:
            index.close()
        if start is not None:
            return record_identity(start.unix_time_ns), n, None
    recording = read_recording(path)
    return recording.identity, len(recording.iterations), recording


def open_indexed(path: str | Path) -> IndexedReader | None:
    """An IndexedReader on a complete recording, or None when it has no usable summary."""
    path = Path(path)
    stream = open_mcap(path)
    try:
        summary = SeekingReader(stream, record_size_limit=RECORD_SIZE_LIMIT).get_summary()
    except (McapError, EndOfFile, struct.error, InvalidMagic, OSError, ValueError, MemoryError):
        summary = None
    if summary is None or not summary.chunk_indexes:
        stream.close()
        return None
    try:
        return IndexedReader(path, stream, summary)
    except RecordingError:
        stream.close()
        raise


def check_integrity(path: str | Path) -> str:
    """'' when nothing in the file contradicts its checksums and structure, else the first damage
    (one line, naming what and where). A file cut short is not damaged (`Recording.problem` says
    where it was cut). A complete file is checked by the CRC of its data section over the raw
    bytes (about 2 GB/s here); only when that fails is it read record by record to name the damage."""
    path = Path(path)
    with open_mcap(path) as stream:  # (the footer and the summary's CRC are checked here)
        if _data_section_intact(stream):
            return ""
        stream.seek(0)
        try:
            for _ in iter_records(stream):
                pass
        except RecordCut:
            return ""
        except FormatError as e:
            return str(e)
    return ""


def _data_section_intact(stream) -> bool:
    """True when the file is complete and the CRC its DataEnd record holds is that of the bytes before it."""
    size = os.fstat(stream.fileno()).st_size
    if size < len(MAGIC) + FOOTER_TAIL + 13:
        return False
    stream.seek(size - FOOTER_TAIL)
    tail = stream.read(FOOTER_TAIL)
    if tail[-len(MAGIC):] != MAGIC or tail[0] != Opcode.FOOTER:
        return False
    summary_start = struct.unpack_from("<Q", tail, 9)[0]
    data_end = (summary_start or size - FOOTER_TAIL) - 13
    if data_end < len(MAGIC):
        return False
    stream.seek(data_end)
    opcode, length, expected = struct.unpack("<BQI", stream.read(13))
    if opcode != Opcode.DATA_END or length != 4 or expected == 0:
        return False
    stream.seek(0)
    computed, left = 0, data_end
    while left:
        block = stream.read(min(left, 1 << 22))
        if not block:
            return False
        computed, left = zlib.crc32(block, computed), left - len(block)
    return computed == expected


FOOTER_TAIL = 1 + 8 + 8 + 8 + 4 + len(MAGIC)  # opcode, length, summary_start, summary_offset_start, crc, magic


def _check_footer(path: Path, stream, size: int) -> None:
    """A file that ends with the closing magic has a footer: check it and the CRC over the summary
    section (mcap's own reader checks neither). A file cut short (no closing magic) is left to the
    front-to-back reader."""
    if size < len(MAGIC) + FOOTER_TAIL:
        return
    stream.seek(size - FOOTER_TAIL)
    tail = stream.read(FOOTER_TAIL)
    if tail[-len(MAGIC):] != MAGIC:
        return
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", tail[:29])
    if opcode != Opcode.FOOTER or length != 8 + 8 + 4:
        raise RecordingError(f"{path}: the footer is damaged")
    if crc == 0:
        raise RecordingError(f"{path}: the summary has no CRC")
    end = size - len(MAGIC) - 4  # the CRC covers the summary and the footer up to the CRC itself
    if not len(MAGIC) < summary_start <= end:
        raise RecordingError(f"{path}: the footer points outside the file")
    stream.seek(summary_start)
    computed, left = 0, end - summary_start
    while left:
        block = stream.read(min(left, 1 << 20))
        if not block:
            raise RecordingError(f"{path}: the file ends inside its summary")
        computed, left = zlib.crc32(block, computed), left - len(block)
    if computed != crc:
        raise RecordingError(f"{path}: CRC check failed in the summary section (index, statistics, metadata index) "
                             "or the footer")


def _dispatch(rec: Recording, topic: str, msg, parts, started):
    if topic == "/run/started":
        started = codec.decode_run_started(msg)
        rec.events.append(started)
    elif started is None:
        raise RecordingError(f"{rec.path}: {topic} message before /run/started")
    elif topic in ITERATION_TOPICS:
        slot = parts.setdefault(int(msg.iteration), {})
        slot[topic] = msg
        if topic == "/iteration/update" and all(t in slot for t in REQUIRED_ITERATION_TOPICS):  # (the last one)
            rec.events.append(codec.decode_iteration(parts.pop(int(msg.iteration))))
    elif topic == "/split/search":
        rec.events.append(codec.decode_split_search(msg, started.split_test))
    elif topic == "/split/batch":
        rec.search_batches[int(msg.iteration)] = codec.decode_batch(msg, f"pooled batch of iteration {msg.iteration}")
    elif topic == "/split/applied":
        rec.events.append(codec.decode_split_applied(msg))
    elif topic == "/run/evaluation":
        rec.events.append(codec.decode_run_evaluation(msg))
    elif topic == "/run/finished":
        rec.events.append(codec.decode_run_finished(msg))
    elif topic == "/run/wall_clock":
        rec.wall_clock.append((msg.event, int(msg.iteration), int(msg.unix_time_ns), msg.elapsed_s))
    return started


# -- following a record another process writes ------------------------------------------------------

class RecordFollower:
    """The events of a record that another process is writing (`gaps train`, `gaps resume`, a sweep's
    worker), read as they become complete in the file: `poll()` returns the events added since the
    last call, an iteration's `IterationDone` only once all its messages are in the file (it is one
    chunk, CRC-checked). The file may be replaced by a longer one with the same start (a resume
    renames its continued record over it): it is then reopened and read on from where it was. A
    file replaced by another record (another identity: `gaps train --force` of a new run there) is
    read from its start, as a new record: its RunStarted comes again (and `records` counts it).

    `finished`: the record's footer was read (its writer closed it). `metadata`: its metadata records.
    `identity`: the record's (`schema.record_identity`), once its start is read.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.finished = False
        self.replaced = 0  # how often the file at `path` was replaced by another (a resume)
        self.records = 1  # how many records were followed: a replacement by another record is one more
        self.identity = ""
        self.iterations = 0  # complete iterations returned so far
        self._emitted_start = False
        self._stream = None
        self._open()

    def _open(self) -> None:
        if self._stream is not None:
            self._stream.close()
        self._stream = None
        try:
            fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            return  # not there yet
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot open ({e.strerror})") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise RecordingError(f"{self.path}: not a regular file; a recording is a regular .mcap file")
        self._stream = os.fdopen(fd, "rb")
        self._offset = 0
        self._topics: dict[int, str] = {}
        self._parts: dict[int, dict[str, object]] = {}
        self._started: RunStarted | None = None
        self._rec = Recording(self.path)
        self.finished = False

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    @property
    def exists(self) -> bool:
        return self._stream is not None

    def writer_alive(self) -> bool | None:
        """Whether a process on this machine holds the record's writer lock (None: cannot tell here)."""
        if self._stream is None:
            return None
        st = os.fstat(self._stream.fileno())
        try:
            locks = Path("/proc/locks").read_text()
        except OSError:
            return None
        key = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
        for line in locks.splitlines():
            parts = line.split()
            if len(parts) >= 6 and parts[1] == "FLOCK" and parts[3] == "WRITE":
                try:
                    major, minor, inode = parts[5].split(":")
                    if (int(major, 16), int(minor, 16), int(inode)) == key:
                        return True
                except ValueError:
                    continue
        return False

    def _was_replaced(self) -> bool:
        try:
            now = os.stat(self.path)
        except FileNotFoundError:
            return False  # (removed: what was read stays)
        if self._stream is None:
            return True
        st = os.fstat(self._stream.fileno())
        return (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino)

    def poll(self) -> list[Event]:
        """The events that became complete since the last call (raises RecordingError on damage)."""
        events = self._read_new()
        if not events and self._was_replaced():
            had = self._stream is not None
            self._open()
            self.replaced += had
            events = self._read_new()
        return events

    def _read_new(self) -> list[Event]:
        if self._stream is None or self.finished:
            return []
        stream, size = self._stream, os.fstat(self._stream.fileno()).st_size
        if size < self._offset:  # (a writer of this project only appends, and replaces by rename)
            raise RecordingError(f"{self.path}: the file was truncated to {size} bytes, below the {self._offset} "
                                 f"already read; it is not a record being written")
        before = len(self._rec.events)
        try:
            while True:
                if self._offset == 0:
                    if size < len(MAGIC):
                        break
                    stream.seek(0)
                    if stream.read(len(MAGIC)) != MAGIC:
                        raise RecordingError(f"{self.path}: not an MCAP file")
                    self._offset = len(MAGIC)
                if size - self._offset < 9:
                    break
                stream.seek(self._offset)
                opcode, length = struct.unpack("<BQ", stream.read(9))
                if length > RECORD_SIZE_LIMIT:
                    raise RecordingError(f"{self.path}: a record of {length} bytes at offset {self._offset}")
                if size - self._offset - 9 < length:
                    break  # being written
                body = stream.read(length)
                self._offset += 9 + length
                self._record(opcode, body)
                if opcode == Opcode.FOOTER:
                    self.finished = True
                    break
        except CRCValidationError as e:
            raise RecordingError(f"{self.path}: CRC check failed after {self.iterations} complete iterations ({e})") from None
        except (FormatError, EndOfFile, struct.error, McapError, UnicodeDecodeError) as e:
            raise RecordingError(f"{self.path}: unreadable after {self.iterations} complete iterations ({e})") from None
        return self._new_events(self._rec.events[before:])

    def _record(self, opcode: int, body: bytes) -> None:
        if opcode == Opcode.CHUNK:
            records = _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(body))), f"chunk at {self._offset}")
        elif opcode in (Opcode.METADATA, Opcode.CHANNEL, Opcode.MESSAGE):
            data = ReadDataStream(io.BytesIO(body))
            records = [Metadata.read(data) if opcode == Opcode.METADATA else Channel.read(data)
                       if opcode == Opcode.CHANNEL else Message.read(data, len(body))]
        else:
            return  # header, indexes, summary: nothing the events need
        for record in records:
            if isinstance(record, Channel):
                self._topics[record.id] = record.topic
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                topic = self._topics.get(record.channel_id)
                if topic in TOPICS:
                    self._started = _dispatch(self._rec, topic, _decode(topic, record.data), self._parts, self._started)

    def _new_events(self, events: list[Event]) -> list[Event]:
        """Drop what was returned before the file was replaced (a continued record repeats its prefix),
        unless it was replaced by another record: that one is new, from its start."""
        identity = self._rec.identity
        if identity and identity != self.identity:
            if self.identity:  # (not the continued record of the one followed so far)
                self.records += 1
                self.iterations, self._emitted_start = 0, False
            self.identity = identity
        out = []
        for e in events:
            if isinstance(e, RunStarted):
                if self._emitted_start:
                    continue
                self._emitted_start = True
            elif hasattr(e, "iteration") and not isinstance(e, IterationDone) and e.iteration < self.iterations:
                continue
            elif isinstance(e, IterationDone):
                if e.iteration < self.iterations:
                    continue
                self.iterations = e.iteration + 1
            out.append(e)
        del self._rec.events[:]  # returned: not kept
        return out
