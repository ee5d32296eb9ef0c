"""The MCAP file layout of a record: whole chunks, written in order, counted only once on disk.

`ChunkWriter` writes the same bytes as `mcap.writer.Writer(compression=..., enable_crcs=True,
enable_data_crcs=True)` driven by `add_message` calls and one `flush()` per chunk (tested
byte for byte), over an `recorders.output.OutputFile`. What it does differently, and why:

* **A chunk is handed over whole** (`add_message` ... `end_chunk()`). Statistics, chunk index
  and summary count a chunk only once all of its bytes are written, so whatever interrupts a
  write (a signal, ENOSPC), the summary never claims more than the file holds.
* **A background writer** (`background=True`): checksums, compression and the write of chunk k
  run on a thread while the caller computes the next iteration (zstd, zlib and file writes
  release the GIL: two cores overlap). At most one chunk is in flight: `end_chunk()` first waits
  for the previous one, so after a kill the file holds every chunk but the last one handed over.
  `wait()` returns once everything handed over is written.
* **zstd contexts live as long as the writer** (the library builds one per chunk), and the
  level follows the chunk's size (`zstd_level`): chunks under 1 MiB come from iterations of a
  few milliseconds (LQR, Minigolf), where level 3 would cost about a tenth of the iteration for
  3-4% of size, and get level -1; larger ones (the MuJoCo tasks, seconds per iteration) get
  level 1, which compresses them as well as level 3 does (measured: within 0.3%) in half the
  time. With the library's level (3) the bytes are the library's (tested).
* **A write error is raised once** (the OSError, from `end_chunk`, `wait` or `finish`) and the
  writer then writes nothing more: no footer after a failure, so the file stays a clean prefix
  of complete chunks that readers read front to back.

`chunks_written` and `last_mark` (the `mark` of the last chunk on disk) say what the file holds.
"""

from __future__ import annotations

import queue
import struct
import threading
import zlib
from collections import defaultdict

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

from .output import OutputFile

MAGIC = b"\x89MCAP0\r\n"
SMALL_CHUNK = 1 << 20  # bytes: below, the fast zstd level


def zstd_level(size: int) -> int:
    """The zstd level of a chunk of `size` uncompressed bytes (see the module doc)."""
    return -1 if size < SMALL_CHUNK else 1
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start time, end time, uncompressed size, crc


def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class ChunkWriter:
    """Writes an MCAP file into `output` (see the module doc). Not thread-safe: one caller thread."""

    def __init__(self, output: OutputFile, compression: str = "zstd", *, background: bool = True) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none; got {compression!r}")
        self.output = output
        self.compression = "" if compression == "none" else compression
        self._zstd: dict[int, zstandard.ZstdCompressor] = {}  # level -> compressor
        self._items: list = []  # the chunk being built: bytes (schema, channel records) or (channel, time, data)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[tuple] = []  # (start, end, offset, length, index offsets, index length, sizes)
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._stats = {"messages": 0, "start": 0, "end": 0}
        self._data_crc = 0
        self.chunks_written = 0
        self.last_mark = None
        self.error: BaseException | None = None
        self.finished = False
        self._jobs: queue.Queue | None = None
        if background:
            self._jobs = queue.Queue()
            self._thread = threading.Thread(target=self._work, name="gaps-mcap-writer", daemon=True)
            self._thread.start()

    # -- what the caller calls ------------------------------------------------------------------

    def start(self, profile: str, library: str) -> None:
        self._submit(self._write_data, MAGIC + _record(Header(profile, library)))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written before the chunk being built (as the mcap library does)."""
        self._submit(self._write_metadata, name, dict(data))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._items.append(_record(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel.id] = channel
        self._items.append(_record(channel))
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int | None = None) -> None:
        """A message of the chunk being built (sequence 0; publish time: the log time unless given)."""
        self._items.append((channel_id, log_time, data) if publish_time in (None, log_time)
                           else (channel_id, log_time, data, publish_time))

    def discard_chunk(self) -> None:
        """Forget the messages added since the last `end_chunk` (schema and channel records stay)."""
        self._items = [item for item in self._items if isinstance(item, bytes)]

    def end_chunk(self, mark=None) -> None:
        """Hand the chunk being built to the writer; `last_mark` becomes `mark` once it is on disk."""
        items, self._items = self._items, []
        if not any(isinstance(item, tuple) for item in items):
            self._items = items  # no message: the library writes no chunk either; keep the definitions
            return
        self._submit(self._write_chunk, items, mark)

    def sync(self) -> None:
        """fsync the file after what was handed over so far (on the writer thread)."""
        self._submit(self.output.sync)

    def wait(self) -> None:
        """Return once everything handed over is written; raise the write error if there was one."""
        if self._jobs is not None:
            self._jobs.join()
        self._raise()

    def finish(self) -> None:
        """Write the data end, the summary and the footer; a no-op after an error (raises it) or a second call."""
        if self.finished:
            return
        self.wait()
        self.finished = True
        self._submit(self._write_summary)
        self.wait()

    def stop(self) -> None:
        """End the writer thread (after what was handed over); the file is not touched further."""
        if self._jobs is not None:
            self._jobs.put(None)
            self._thread.join()
            self._jobs = None

    # -- the writer thread ----------------------------------------------------------------------

    def _submit(self, job, *args) -> None:
        self._raise()
        if self._jobs is None:
            self._run(job, args)
            self._raise()
            return
        self._jobs.join()  # at most one job in flight: the file is never more than one chunk behind
        self._raise()
        self._jobs.put((job, args))

    def _work(self) -> None:
        while True:
            item = self._jobs.get()
            try:
                if item is None:
                    return
                self._run(*item)
            finally:
                self._jobs.task_done()

    def _run(self, job, args) -> None:
        if self.error is not None:
            return
        try:
            job(*args)
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread by _raise
            self.error = e

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    # -- bytes ----------------------------------------------------------------------------------

    def _write_data(self, data) -> None:
        """bytes, or a list of bytes written as one."""
        self.output.write(data)
        crc = self._data_crc
        for part in data if isinstance(data, list) else (data,):
            crc = zlib.crc32(part, crc)
        self._data_crc = crc

    def _write_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self.output.position
        record = _record(Metadata(name=name, metadata=data))
        self._write_data(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def _write_chunk(self, items: list, mark) -> None:
        parts, indexes = [], {}
        offset = 0
        pack = _MESSAGE.pack
        for item in items:
            if type(item) is bytes:
                parts.append(item)
                offset += len(item)
                continue
            channel, t, data = item[:3]
            parts += (pack(Opcode.MESSAGE, 22 + len(data), channel, 0, t, item[3] if len(item) > 3 else t), data)
            indexes.setdefault(channel, []).append((t, offset))
            offset += 31 + len(data)  # 1 + 8 + 22 bytes of record head
        body = b"".join(parts)
        times = [t for entries in indexes.values() for t, _ in entries]
        start, end = min(times), max(times)
        if self.compression == "zstd":
            level = zstd_level(len(body))
            if level not in self._zstd:
                self._zstd[level] = zstandard.ZstdCompressor(level=level)
            data = self._zstd[level].compress(body)
        elif self.compression == "lz4":
            data = lz4.frame.compress(body)
        else:
            data = body
        name = self.compression.encode()
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, 8 * 3 + 4 + 4 + len(name) + 8 + len(data), start, end, len(body),
                                zlib.crc32(body)) + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(data))
        chunk_start = self.output.position
        at = chunk_start + len(head) + len(data)  # the message indexes follow the chunk
        records, index_offsets = [head, data], {}
        for channel, entries in indexes.items():
            index_offsets[channel] = at
            record = struct.pack(f"<BQHI{2 * len(entries)}Q", Opcode.MESSAGE_INDEX, 6 + 16 * len(entries), channel,
                                 16 * len(entries), *(v for entry in entries for v in entry))
            records.append(record)
            at += len(record)
        self._write_data(records)
        # On disk: only now does the summary count it. (Kept as a tuple of ints until the summary is
        # written: a few hundred bytes per iteration that the garbage collector need not track.)
        self._chunk_indexes.append((start, end, chunk_start, len(head) + len(data), tuple(index_offsets.items()),
                                    at - chunk_start - len(head) - len(data), len(data), len(body)))
        stats = self._stats
        stats["start"] = start if stats["messages"] == 0 else min(stats["start"], start)
        stats["end"] = max(stats["end"], end)
        stats["messages"] += len(times)
        for channel, entries in indexes.items():
            self._counts[channel] += len(entries)
        self.chunks_written += 1
        if mark is not None:
            self.last_mark = mark

    def _write_summary(self) -> None:
        self._write_data(_record(DataEnd(self._data_crc)))
        summary_start = self.output.position
        groups: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, b"".join(_record(s) for s in self._schemas.values())),
            (Opcode.CHANNEL, b"".join(_record(c) for c in self._channels.values())),
            (Opcode.STATISTICS, _record(Statistics(
                message_count=self._stats["messages"], schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=0, metadata_count=len(self._metadata_indexes),
                chunk_count=len(self._chunk_indexes), message_start_time=self._stats["start"],
                message_end_time=self._stats["end"], channel_message_counts=dict(self._counts)))),
            (Opcode.CHUNK_INDEX, b"".join(_record(ChunkIndex(
                message_start_time=start, message_end_time=end, chunk_start_offset=offset, chunk_length=length,
                message_index_offsets=dict(offsets), message_index_length=index_length,
                compression=self.compression, compressed_size=compressed, uncompressed_size=uncompressed))
                for start, end, offset, length, offsets, index_length, compressed, uncompressed in self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, b""),
            (Opcode.METADATA_INDEX, b"".join(_record(i) for i in self._metadata_indexes)),
        ]
        summary, offsets, at = [], [], summary_start
        for opcode, data in groups:
            summary.append(data)
            offsets.append(_record(SummaryOffset(group_opcode=opcode, group_start=at, group_length=len(data))))
            at += len(data)
        summary_offset_start = at
        summary_data = b"".join(summary + offsets)
        head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        crc = zlib.crc32(head, zlib.crc32(summary_data))
        footer = _record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self.output.write(summary_data + footer + MAGIC)
