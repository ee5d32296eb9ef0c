"""Read a GAPS recording back into the events that `gaps.train` emitted.

Reads the file front to back with CRC checks, so it works on a complete file and on one cut
short by a crash (no summary, no footer): every record before the cut is used, and an
iteration counts only when all of its messages were read. Nothing is unpickled or evaluated;
arrays are validated before they are allocated (`recorders.schema.decode_array`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from gaps.events import Event, IterationDone, RunStarted

from . import codec
from .schema import CLASSES, FORMAT_VERSION, ITERATION_TOPICS, PACKAGE, TOPICS, FormatError

MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 1 << 31  # refuse records above 2 GiB instead of allocating them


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

    def of(self, kind: type) -> list:
        return [e for e in self.events if isinstance(e, kind)]

    @property
    def iterations(self) -> list[IterationDone]:
        return self.of(IterationDone)


def read_recording(path: str | Path) -> Recording:
    """All events of a recording, in the order they were recorded. Raises RecordingError."""
    path = Path(path)
    try:
        stream = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None
    with stream:
        if stream.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        stream.seek(0)
        rec = Recording(path)
        topics: dict[int, str] = {}
        parts: dict[int, dict[str, object]] = {}
        started: RunStarted | None = None
        footer = False
        reader = StreamReader(stream, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT)
        try:
            for record in reader.records:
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
                    msg = CLASSES[TOPICS[topic]].FromString(record.data)
                    started = _dispatch(rec, topic, msg, parts, started)
        except CRCValidationError as e:
            raise RecordingError(f"{path}: CRC check failed after {len(rec.iterations)} complete iterations ({e})") from None
        except (EndOfFile, struct.error, RecordLengthLimitExceeded, InvalidMagic) as e:
            rec.problem = f"cut short after {len(rec.iterations)} complete iterations ({type(e).__name__})"
        except McapError as e:
            rec.problem = f"unreadable after {len(rec.iterations)} complete iterations ({e})"
        except FormatError as e:
            raise RecordingError(f"{path}: {e}") from None
        rec.complete = footer and not rec.problem  # footer and closing magic both read
        if not footer and not rec.problem:
            rec.problem = f"no footer: cut short after {len(rec.iterations)} complete iterations"
        if started is None:
            raise RecordingError(f"{path}: no /run/started message; not a GAPS recording or cut before it")
        return rec


def _dispatch(rec: Recording, topic: str, msg, parts, started):
    if topic == "/run/started":
        if msg.format_version > FORMAT_VERSION:
            raise RecordingError(
                f"{rec.path}: recording format {msg.format_version} is newer than this reader's {FORMAT_VERSION}; "
                "upgrade gaps-toolkit"
            )
        started = codec.decode_run_started(msg)
        rec.events.append(started)
    elif started is None:
        raise RecordingError(f"{rec.path}: {topic} message before /run/started")
    elif topic in ITERATION_TOPICS:
        slot = parts.setdefault(int(msg.iteration), {})
        slot[topic] = msg
        if len(slot) == len(ITERATION_TOPICS):
            rec.events.append(codec.decode_iteration(parts.pop(int(msg.iteration))))
    elif topic == "/split/search":
        rec.events.append(codec.decode_split_search(msg, started.split_test))
    elif topic == "/split/applied":
        rec.events.append(codec.decode_split_applied(msg))
    elif topic == "/run/finished":
        rec.events.append(codec.decode_run_finished(msg))
    elif topic == "/run/wall_clock":
        rec.wall_clock.append((msg.event, int(msg.iteration), int(msg.unix_time_ns), msg.elapsed_s))
    return started
