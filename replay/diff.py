"""Compare two recordings message by message (all topics but the wall clock)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import json
import struct

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata

from mcap.stream_reader import CRCValidationError

from gaps.config import RESULT_NEUTRAL
from recorders.mcap_reader import RecordingError, iter_records, open_mcap
from recorders.schema import FORMAT_VERSION, NS_PER_ITERATION, WALL_CLOCK_TOPIC, FormatError


@dataclass
class DiffResult:
    identical: bool
    iteration: int | None = None  # first iteration whose recorded data differ (-1: only the run's start)
    topic: str | None = None
    detail: str = ""
    config_differences: dict | None = None  # setting -> [value in A, value in B]
    neutral_differences: dict | None = None  # the same for settings that cannot change results (threads)

    def as_dict(self) -> dict:
        return {"identical": self.identical, "iteration": self.iteration, "topic": self.topic, "detail": self.detail,
                "config_differences": self.config_differences or {},
                "neutral_differences": self.neutral_differences or {}}


START_TOPICS = ("/run/started",)  # compared through the config, reported separately


def _messages(path: Path, config: dict):
    """(topic, log_time, data) of every message but the wall clock and the run's start, in file order."""
    topics: dict[int, str] = {}
    last = 0
    with open_mcap(path) as stream:
        try:
            for record in iter_records(stream):
                if isinstance(record, Message):
                    last = record.log_time
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Metadata) and record.name == "gaps.run":
                    version = record.metadata.get("format_version", "")
                    if not version.isdigit() or int(version) > FORMAT_VERSION:
                        raise RecordingError(f"{path}: recording format {version!r} is not one this reader knows "
                                             f"(up to {FORMAT_VERSION})")
                    try:
                        settings = json.loads(record.metadata.get("config_json", "{}"))
                    except (ValueError, RecursionError):
                        settings = None
                    config.update(settings if isinstance(settings, dict) else {"config_json": "unreadable"})
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id, "?")
                    if topic != WALL_CLOCK_TOPIC and topic not in START_TOPICS:
                        yield topic, record.log_time, record.data
        except (EndOfFile, struct.error, McapError) as e:  # a file cut short ends after its last message
            yield "end of file (cut short)", last + 1, type(e).__name__.encode()
        except FormatError as e:
            raise RecordingError(f"{path}: {e}") from None
        except CRCValidationError:
            raise RecordingError(f"{path}: CRC check failed") from None


def _iteration(log_time: int) -> int:
    return log_time // NS_PER_ITERATION - 1


def _first_difference(left, right) -> DiffResult | None:
    while True:
        x, y = next(left, None), next(right, None)
        if x is None and y is None:
            return None
        if x is None or y is None:
            longer, other = (y, "first") if x is None else (x, "second")
            return DiffResult(False, _iteration(longer[1]), longer[0], f"the {other} recording ends before this message")
        if x[:2] != y[:2]:
            first = x if x[1] <= y[1] else y
            return DiffResult(False, _iteration(first[1]), first[0], f"different messages: {x[0]} vs {y[0]}")
        if x[2] != y[2]:
            return DiffResult(False, _iteration(x[1]), x[0], "same message, different content")


def diff(a: str | Path, b: str | Path) -> DiffResult:
    """Identical, or the first iteration and topic where two recordings' data differ, plus the
    settings whose values differ. Settings that cannot change results (`gaps.config.RESULT_NEUTRAL`:
    threads) are reported apart and do not make two records different."""
    config_a: dict = {}
    config_b: dict = {}
    first = _first_difference(_messages(Path(a), config_a), _messages(Path(b), config_b))
    for path, config in ((a, config_a), (b, config_b)):
        if not config:
            raise RecordingError(f"{path}: no gaps.run metadata; not a GAPS recording")
    differ = {k: [config_a.get(k), config_b.get(k)] for k in sorted(set(config_a) | set(config_b))
              if config_a.get(k) != config_b.get(k)}
    neutral = {k: v for k, v in differ.items() if k in RESULT_NEUTRAL}
    settings = {k: v for k, v in differ.items() if k not in RESULT_NEUTRAL}
    if first is None and not settings:
        return DiffResult(True, neutral_differences=neutral)
    if first is None:
        first = DiffResult(False, -1, "/run/started", "only the settings differ")
    first.config_differences, first.neutral_differences = settings, neutral
    return first
