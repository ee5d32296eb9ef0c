"""The MCAP recorder: every training event, written incrementally to one self-describing file.

Crash safety: the events of one iteration are buffered and written as one chunk when its
`IterationDone` arrives, then the file is flushed. A process killed at any moment therefore
leaves complete chunks for every completed iteration; `recorders.mcap_reader` reads them back
from a file without footer. `close()` (also on Ctrl-C, via the CLI) writes the summary and
footer. Memory stays bounded: only the current iteration and the small chunk index are held.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

import gaps
from gaps.events import Event, IterationDone, RunEvaluated, RunFinished, RunStarted, SplitApplied, SplitSearched

from . import codec
from .schema import CLASSES, FORMAT_VERSION, PROFILE, TOPICS, WALL_CLOCK_TOPIC, log_time

RECORD_DTYPES = {"float64": "<f8", "float32": "<f4"}
RECORD_BATCHES = ("all", "searches", "none")  # which iterations keep their batch (/iteration/batch)
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
VERSIONED_PACKAGES = ("gaps-toolkit", "numpy", "scipy", "mcap", "mcap-protobuf-support", "protobuf", "rerun-sdk")


class RecordingExists(FileExistsError):
    pass


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_state() -> dict[str, str]:
    """Commit and dirty flag of the checkout the `gaps` package runs from, if it is one."""
    root = Path(gaps.__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return {"git_commit": "", "git_dirty": "unknown (not a git checkout)"}
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain"], capture_output=True, text=True, timeout=10
        )
        return {"git_commit": commit.stdout.strip(), "git_dirty": "true" if status.stdout.strip() else "false"}
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "", "git_dirty": "unknown (git not available)"}


class McapRecorder:
    """A `gaps.events.Recorder` writing `path` (refuses to overwrite unless force=True)."""

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        force: bool = False,
        record_dtype: str = "float64",
        compression: str = "zstd",
        command_line: list[str] | None = None,
        record_batches: str = "all",
    ) -> None:
        if record_dtype not in RECORD_DTYPES:
            raise ValueError(f"record dtype must be one of {', '.join(RECORD_DTYPES)}; got {record_dtype!r}")
        if record_batches not in RECORD_BATCHES:
            raise ValueError(f"record batches must be one of {', '.join(RECORD_BATCHES)}; got {record_batches!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}; got {compression!r}")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb" if force else "xb")
        except FileExistsError:
            raise RecordingExists(f"{self.path} exists; refusing to overwrite it (use --force)") from None
        self.record_dtype = record_dtype
        self.compression = compression
        self.record_batches = record_batches
        self._searched = False  # a split search ran in the current iteration
        self._dtype = RECORD_DTYPES[record_dtype]
        self._command_line = list(sys.argv if command_line is None else command_line)
        # Chunks are cut by flush() once per iteration; the size limit only guards huge iterations.
        self._writer = Writer(
            self._file, chunk_size=64 * 1024 * 1024, compression=COMPRESSIONS[compression],
            enable_crcs=True, enable_data_crcs=True,
        )
        self._writer.start(profile=PROFILE, library=f"gaps-toolkit {package_versions()['gaps-toolkit']}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._t0 = time.monotonic()
        self._pending_partition = None  # split applied during the current iteration
        self._epoch = 0
        self._closed = False
        self.iterations_written = 0

    # -- low level --------------------------------------------------------------------------

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            kind = TOPICS[topic]
            if kind not in self._schemas:
                self._schemas[kind] = register_schema(self._writer, CLASSES[kind])
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", self._schemas[kind])
        return self._channels[topic]

    def _write(self, topic: str, message, iteration: int) -> None:
        t = log_time(iteration)
        self._writer.add_message(
            self._channel(topic), log_time=t, data=message.SerializeToString(deterministic=True), publish_time=t
        )

    def _wall_clock(self, event: str, iteration: int, at: int) -> None:
        msg = CLASSES["WallClock"](
            event=event, iteration=iteration, unix_time_ns=time.time_ns(), elapsed_s=time.monotonic() - self._t0
        )
        self._write(WALL_CLOCK_TOPIC, msg, at)

    # -- Recorder protocol ------------------------------------------------------------------

    def record(self, event: Event) -> None:
        if isinstance(event, RunStarted):
            self._run_started(event)
        elif isinstance(event, SplitSearched):
            self._searched = True
            self._write("/split/search", codec.encode_split_search(event), event.iteration)
        elif isinstance(event, SplitApplied):
            self._pending_partition = event
            self._write("/split/applied", codec.encode_split_applied(event), event.iteration)
        elif isinstance(event, IterationDone):
            self._iteration_done(event)
        elif isinstance(event, RunEvaluated):
            self._write("/run/evaluation", codec.encode_run_evaluation(event, self._seed), event.iterations)
        elif isinstance(event, RunFinished):
            at = event.iterations
            self._write("/run/finished", codec.encode_run_finished(event), at)
            self._wall_clock("finish", event.iterations, at)
            self._writer.flush()

    def _run_started(self, e: RunStarted) -> None:
        started = codec.encode_run_started(e, self._dtype, FORMAT_VERSION, self.record_batches)
        run = {
            "format_version": str(FORMAT_VERSION),
            "config_json": started.config_json,
            "seed": str(e.config.seed),
            "command_line": " ".join(self._command_line),
            "record_dtype": self.record_dtype,
            "compression": self.compression,
            "record_batches": self.record_batches,
            **git_state(),
        }
        self._write_metadata(run, e.config.seed)
        self._write("/run/started", started, -1)
        self._write("/partition", codec.encode_partition_snapshot(0, 0, e.partition, e.initial_params), -1)
        self._wall_clock("start", -1, -1)
        self._writer.flush()

    def _write_metadata(self, run: dict[str, str], seed: int) -> None:
        self._seed = seed
        self._writer.add_metadata("gaps.run", run)
        self._writer.add_metadata("gaps.versions", package_versions())

    # -- continuing a record (gaps resume) --------------------------------------------------

    @classmethod
    def continuing(cls, path: str | os.PathLike, *, seed: int, record_dtype: str = "float64",
                   compression: str = "zstd", record_batches: str = "all", force: bool = False) -> "McapRecorder":
        """A recorder for a record that continues another one (`replay.resume`).

        The caller copies the original's messages with `copy_message` / `end_chunk`, writes the
        metadata with `write_run_metadata`, then feeds the continued run's events to `record`
        as usual (RunStarted excluded: it is among the copied messages).
        """
        recorder = cls(path, force=force, record_dtype=record_dtype, compression=compression,
                       record_batches=record_batches)
        recorder._seed = seed
        return recorder

    def write_run_metadata(self, run: dict[str, str]) -> None:
        """The `gaps.run` and `gaps.versions` metadata records (of a continued record)."""
        self._write_metadata(run, self._seed)

    @property
    def file(self):
        return self._file

    def sync(self) -> None:
        """Everything written so far, on disk (fsync)."""
        self._writer.flush()
        os.fsync(self._file.fileno())

    def copy_message(self, topic: str, log_time: int, publish_time: int, data: bytes) -> None:
        """Write an already-serialized message of `topic` as it stands (times and bytes kept)."""
        self._writer.add_message(self._channel(topic), log_time=log_time, data=data, publish_time=publish_time)

    def end_chunk(self, completed_iterations: int | None = None) -> None:
        """Close the current chunk (one per iteration, as in a live run) and flush it."""
        self._writer.flush()
        if completed_iterations is not None:
            self.iterations_written = completed_iterations

    def _iteration_done(self, e: IterationDone) -> None:
        keep_batch = self.record_batches == "all" or (self.record_batches == "searches" and self._searched)
        self._searched = False
        for topic, msg in codec.encode_iteration(e, self._dtype, with_batch=keep_batch).items():
            self._write(topic, msg, e.iteration)
        if self._pending_partition is not None:
            split = self._pending_partition
            snapshot = codec.encode_partition_snapshot(e.iteration + 1, split.new_epoch, split.partition, e.params_after)
            self._write("/partition", snapshot, e.iteration)
            self._pending_partition = None
        self._wall_clock("iteration", e.iteration, e.iteration)
        self._writer.flush()  # one chunk per iteration: complete on disk before the next begins
        self.iterations_written += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()


def default_recording_path(config, folder: str | os.PathLike = "recordings") -> Path:
    """recordings/<env>-<algo>-seed<seed>-<UTC time>.mcap"""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path(folder) / f"{config.env}-{config.algo}-seed{config.seed}-{stamp}.mcap"
