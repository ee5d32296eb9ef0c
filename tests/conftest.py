"""Shared helpers for the tests."""

from __future__ import annotations

import gaps  # noqa: I001 - first, as in the gaps command: pins numpy's CPU paths before numpy loads

import dataclasses
import numbers
import platform
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from gaps import ListRecorder, cpu_dispatch, train
from gaps.events import Tee
from recorders.mcap_reader import RecordingError, read_recording
from recorders.mcap_recorder import McapRecorder

WALL_CLOCK = "/run/wall_clock"


def pytest_configure(config) -> None:
    """The suite's expected bits (the committed sample, exact re-checks) hold on every x86-64 CPU
    only with the pinned CPU paths: refuse to run without them, saying why."""
    outcome = cpu_dispatch.outcome()
    if platform.machine() in cpu_dispatch.X86_64 and outcome.get("applied") != "yes":
        kept = [name for name in ("NPY_ENABLE_CPU_FEATURES", *cpu_dispatch.PINNED_ENVIRONMENT, cpu_dispatch.OPT_OUT)
                if name in outcome.get("reason", "")]  # the variables that stopped the pin
        how = f"; run them without it: env {' '.join(f'-u {n}' for n in kept)} make test" if kept else ""
        raise pytest.UsageError("the tests need numpy's and OpenBLAS's CPU paths pinned (gaps.cpu_dispatch): "
                                f"{outcome.get('reason', 'pin() did not run')}{how}")


def assert_same(a, b, path: str = "event") -> None:
    """Recursive, bit-exact equality of events: dataclasses, arrays (dtype and shape too), NaN == NaN."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype, f"{path}: dtype {a.dtype} != {b.dtype}"
        assert a.shape == b.shape, f"{path}: shape {a.shape} != {b.shape}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f"{path}: values differ"
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{path}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        pass
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"
        both_numbers = isinstance(a, numbers.Number) and isinstance(b, numbers.Number)
        assert type(a) is type(b) or both_numbers, f"{path}: {type(a).__name__} != {type(b).__name__}"


def record_messages(path) -> dict[str, list[tuple[int, int, bytes]]]:
    """topic -> [(log_time, publish_time, data)] of every message but the wall clock."""
    out, channels = defaultdict(list), {}
    with open(path, "rb") as f:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            elif isinstance(r, Message) and channels[r.channel_id] != WALL_CLOCK:
                out[channels[r.channel_id]].append((r.log_time, r.publish_time, r.data))
    return dict(out)


def assert_identical(path, reference) -> None:
    got, want = record_messages(path), record_messages(reference)
    assert sorted(got) == sorted(want), (sorted(got), sorted(want))
    for topic in want:
        assert len(got[topic]) == len(want[topic]), (topic, len(got[topic]), len(want[topic]))
        for i, (a, b) in enumerate(zip(got[topic], want[topic])):
            assert a == b, f"{topic} message {i} differs"


def cli_in_process(capsys, *args: str) -> tuple[int, str, str]:
    """The `gaps` command line in this process (fast): (exit code, stdout, stderr)."""
    from replay.cli import main  # noqa: PLC0415

    try:
        code = main(list(args))
    except SystemExit as e:  # argparse errors
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def write_events(path, events) -> None:
    """A record of `events` as `gaps.train` would have emitted them (e.g. tampered copies)."""
    rec = McapRecorder(path, command_line=["test"])
    for e in events:
        rec.record(e)
    rec.close()


def record_run(config, path) -> ListRecorder:
    """Train `config` into the record `path`; returns the live events beside it."""
    live = ListRecorder()
    rec = McapRecorder(path, command_line=["test"])
    try:
        train(config, Tee(live, rec))
    finally:
        rec.close()
    return live


def record_config(config: dict, path: Path, **options) -> Path:
    """Train Config(**config) into the record `path` (McapRecorder options: record_batches, ...)."""
    from gaps import Config  # noqa: PLC0415

    rec = McapRecorder(path, command_line=["test"], **options)
    try:
        train(Config(**config), rec)
    finally:
        rec.close()
    return path


def wait_for_iterations(path: Path, n: int, timeout: float = 60.0) -> int:
    """Poll the record another process is writing until it reads `n` complete iterations."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > 0:
            try:
                done = len(read_recording(path).iterations)
            except RecordingError:
                done = 0
            if done >= n:
                return done
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} iterations in {path} after {timeout} s")
