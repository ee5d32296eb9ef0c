"""Compare two recordings message by message (all topics but the wall clock).

Messages whose bytes are equal are equal. Where they differ, both are decoded and compared
field by field (`replay.rounding`): a decision that differs (a valid flag, a chosen candidate,
a partition, a count, a setting, a message one record has and the other not) makes the records
different; computed values that differ only in the last bits make them *equal up to rounding*,
with the largest distance in ulps and where it is. The first difference is named by its field
path, both values and the size of the difference.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

from google.protobuf.message import DecodeError
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import CRCValidationError

from gaps.config import RESULT_NEUTRAL
from recorders.mcap_reader import RecordingError, iter_records, open_mcap
from recorders.platform_info import compare as compare_platforms
from recorders.schema import (CLASSES, FORMAT_VERSION, NS_PER_ITERATION, TOPICS, WALL_CLOCK_TOPIC, FormatError,
                              decode_array)

from .rounding import ULP_BOUND, Discrepancy, RoundingSummary, compare_values, ulps_text


@dataclass
class DiffResult:
    identical: bool
    iteration: int | None = None  # first iteration whose recorded data differ (-1: only the run's start)
    topic: str | None = None
    detail: str = ""  # the first difference: field path, both values, its size
    config_differences: dict | None = None  # setting -> [value in A, value in B]
    neutral_differences: dict | None = None  # the same for settings that cannot change results (threads)
    first: Discrepancy | None = None  # the first difference, field by field
    rounding: RoundingSummary = field(default_factory=RoundingSummary)  # every field that differs, told apart
    platform: str = ""  # what the two records' platforms mean for exactness
    same_numerics: bool | None = None

    @property
    def equal_up_to_rounding(self) -> bool:
        """Not identical, but every decision is and every value is within `ULP_BOUND` ulps."""
        return not self.identical and not self.config_differences and self.rounding.within(ULP_BOUND)

    def within(self, ulps: float) -> bool:
        return self.identical or (not self.config_differences and self.topic != "end of file (cut short)"
                                  and self.rounding.within(ulps))

    def as_dict(self) -> dict:
        return {"identical": self.identical, "equal_up_to_rounding": self.equal_up_to_rounding,
                "iteration": self.iteration, "topic": self.topic, "detail": self.detail,
                "first": None if self.first is None else self.first.as_dict(),
                "config_differences": self.config_differences or {},
                "neutral_differences": self.neutral_differences or {},
                "platform": self.platform, "same_numerics": self.same_numerics,
                **self.rounding.as_dict(ULP_BOUND)}


START_TOPICS = ("/run/started",)  # compared through the config, reported separately
MAX_LISTED = 200  # discrepancies kept per kind (the counts and the worst are exact)


def _messages(path: Path, config: dict, platform: dict):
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
                elif isinstance(record, Metadata) and record.name == "gaps.platform":
                    platform.clear()
                    platform.update(record.metadata)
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


def message_fields(msg, where: str = "") -> dict:
    """A decoded protobuf message of the record as {field: value}: Arrays as numpy arrays, named
    arrays as a dict, nested messages as dicts, repeated scalars as tuples."""
    out: dict = {}
    for f in msg.DESCRIPTOR.fields:
        value = getattr(msg, f.name)
        name = f"{where}{f.name}"
        repeated = f.is_repeated
        if f.message_type is not None and not repeated and not msg.HasField(f.name):
            out[f.name] = None  # a field this message does not carry (e.g. an older record's)
            continue
        if f.message_type is not None and f.message_type.name == "Array":
            out[f.name] = decode_array(value, name) if not repeated else [decode_array(v, name) for v in value]
        elif f.message_type is not None and f.message_type.name == "NamedArray":
            out[f.name] = {v.name: decode_array(v.array, f"{name}.{v.name}") for v in value}
        elif f.message_type is not None:
            out[f.name] = (message_fields(value, name + ".") if not repeated
                           else [message_fields(v, name + ".") for v in value])
        elif repeated:
            out[f.name] = tuple(value)
        else:
            out[f.name] = value
    return out


def _decode(topic: str, data: bytes) -> dict | None:
    kind = TOPICS.get(topic)
    if kind is None:
        return None
    try:
        return message_fields(CLASSES[kind].FromString(data))
    except (DecodeError, FormatError, ValueError):
        return None


def _field_differences(topic: str, x: bytes, y: bytes, iteration: int) -> list[Discrepancy]:
    """The fields in which two versions of one message differ."""
    a, b = _decode(topic, x), _decode(topic, y)
    if a is None or b is None:
        return [Discrepancy(iteration, topic, topic, "decision", "same message, undecodable content differs")]
    name = f"search {a.get('attempt', '?')}" if topic == "/split/search" else topic.rsplit("/", 1)[-1]
    out: list[Discrepancy] = []
    compare_values(a, b, name, iteration, topic, out)
    return out or [Discrepancy(iteration, topic, name, "decision", "same fields, different encoding")]


def _compare_streams(left, right) -> tuple[Discrepancy | None, RoundingSummary]:
    """The first difference of two message streams, and every difference told apart."""
    first: Discrepancy | None = None
    summary = RoundingSummary()

    def note(d: Discrepancy) -> None:
        nonlocal first
        first = first or d
        bucket = summary.decisions if d.kind == "decision" else summary.values
        if d.kind == "decision":
            summary.decision_count += 1
        else:
            summary.value_count += 1
        if len(bucket) < MAX_LISTED:
            bucket.append(d)
        elif d.kind == "value" and d.ulps > summary.max_ulps:
            bucket[-1] = d  # keep the worst

    while True:
        x, y = next(left, None), next(right, None)
        if x is None and y is None:
            break
        if x is None or y is None:
            longer, other = (y, "first") if x is None else (x, "second")
            note(Discrepancy(_iteration(longer[1]), longer[0], longer[0], "decision",
                             f"the {other} recording ends before this message"))
            break
        if x[:2] != y[:2]:
            earlier = x if x[1] <= y[1] else y
            note(Discrepancy(_iteration(earlier[1]), earlier[0], earlier[0], "decision",
                             f"different messages: {x[0]} vs {y[0]}"))
            break
        if x[2] != y[2]:
            for d in _field_differences(x[0], x[2], y[2], _iteration(x[1])):
                note(d)
    return first, summary


def diff(a: str | Path, b: str | Path) -> DiffResult:
    """Identical, equal up to rounding, or different: the first difference (iteration, topic,
    field, both values, its size) and every differing field told apart (decisions, values in
    ulps), plus the settings whose values differ. Settings that cannot change results
    (`gaps.config.RESULT_NEUTRAL`: threads) are reported apart and do not make two records
    different."""
    config_a: dict = {}
    config_b: dict = {}
    platform_a: dict = {}
    platform_b: dict = {}
    first, rounding = _compare_streams(_messages(Path(a), config_a, platform_a),
                                       _messages(Path(b), config_b, platform_b))
    for path, config in ((a, config_a), (b, config_b)):
        if not config:
            raise RecordingError(f"{path}: no gaps.run metadata; not a GAPS recording")
    differ = {k: [config_a.get(k), config_b.get(k)] for k in sorted(set(config_a) | set(config_b))
              if config_a.get(k) != config_b.get(k)}
    neutral = {k: v for k, v in differ.items() if k in RESULT_NEUTRAL}
    settings = {k: v for k, v in differ.items() if k not in RESULT_NEUTRAL}
    if platform_a and platform_b:
        where = compare_platforms(platform_a, platform_b, "A")
        platform = where.sentence.replace(" here:", " B:").replace("this platform", "B's platform")
        same = where.same_numerics
    else:
        platform, same = ("A names no platform" if not platform_a else "B names no platform"), None
    if first is None and not settings:
        return DiffResult(True, neutral_differences=neutral, platform=platform, same_numerics=same)
    if first is None:
        result = DiffResult(False, -1, "/run/started", "only the settings differ")
    else:
        result = DiffResult(False, first.iteration, first.what, _describe(first), first=first)
    result.config_differences, result.neutral_differences = settings, neutral
    result.rounding, result.platform, result.same_numerics = rounding, platform, same
    return result


def _describe(d: Discrepancy) -> str:
    if d.path == d.what:  # a structural difference: no field to name
        return d.detail
    size = ""
    if d.kind == "value" and math.isfinite(d.ulps):
        size = f" (|Δ| {d.abs_difference:.3g}, {ulps_text(d.ulps)})"
    return f"{d.path}: {d.detail}{size}"
