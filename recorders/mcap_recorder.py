"""The MCAP recorder: every training event, written incrementally to one self-describing file.

Crash safety: the events of one iteration are gathered and handed to the file writer
(`recorders.mcap_writer.ChunkWriter`) as one chunk when its `IterationDone` arrives; the writer
compresses and writes it while the next iteration is computed, and waits for it before taking
the next. A process killed at any moment therefore leaves complete chunks for every completed
iteration but at most the last one; `recorders.mcap_reader` reads them from a file without
footer. Messages of an iteration that never completes (searches of an interrupted expansion)
are not written, and `RunFinished` describes what the file holds. `close()` (also on Ctrl-C
and SIGTERM, via the CLI) writes the summary and footer and fsyncs the file; with
fsync="iteration" every chunk is fsynced too.

The file is owned through `recorders.output.OutputFile`: written beside PATH, locked, and
published at PATH (never truncating an existing file) once the run's start is on disk. A write
error (full disk) raises `RecordingWriteError` naming the file and what it holds; the file
written so far is kept, without footer. Memory stays bounded: only the current iteration and
the small chunk index are held.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
import time
from collections import deque
from dataclasses import replace
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import NoReturn

from mcap_protobuf.schema import register_schema

import gaps
from gaps.events import Event, IterationDone, RunEvaluated, RunFinished, RunStarted, SplitApplied, SplitSearched

from . import codec
from .mcap_writer import ChunkWriter
from .output import OutputExists, OutputFile
from .platform_info import describe as describe_platform
from .schema import CLASSES, FORMAT_VERSION, PROFILE, TOPICS, WALL_CLOCK_TOPIC, log_time, record_identity

RECORD_DTYPES = {"float64": "<f8", "float32": "<f4"}
RECORD_BATCHES = ("all", "searches", "none")  # which iterations keep their batch (/iteration/batch)
COMPRESSIONS = ("zstd", "lz4", "none")
FSYNC_POLICIES = ("close", "iteration")
# (the simulator's versions decide what a MuJoCo episode returns)
VERSIONED_PACKAGES = ("gaps-toolkit", "numpy", "scipy", "mcap", "mcap-protobuf-support", "protobuf", "rerun-sdk",
                      "mujoco", "gymnasium")

RecordingExists = OutputExists  # the name callers have used since the first release


class RecordingWriteError(OSError):
    """Writing the record failed (a full disk, an I/O error). The message is one line: the file,
    the cause, and what the file holds (it is kept: every complete iteration reads)."""

    def __init__(self, path: Path, cause: OSError, iterations: int, published: bool, finished: bool = False) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path, self.iterations, self.published, self.finished = Path(path), iterations, published, finished

    def __str__(self) -> str:
        head = f"cannot write {self.path}: {self.strerror}"
        if not self.published:
            return f"{head}; nothing was written"
        if self.finished:
            return (f"{head} while writing its index; it holds all {self.iterations} iterations "
                    "(no summary: readers read it front to back)")
        if self.iterations == 0:
            return f"{head}; it is kept but holds no complete iteration"
        return f"{head}; it is kept and holds iterations 0..{self.iterations - 1} ({self.iterations} complete)"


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
        top = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                             timeout=10)
        # (a package installed into a venv inside some other repository is not that repository's checkout)
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != root:
            return {"git_commit": "", "git_dirty": "unknown (not a git checkout)"}
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return {"git_commit": "", "git_dirty": "unknown (not a git checkout)"}
        status = subprocess.run(  # (untracked files, e.g. records written into the checkout, are not its code)
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
            timeout=10,
        )
        if status.returncode != 0:  # (an empty answer of a failed status is no evidence of a clean tree)
            return {"git_commit": commit.stdout.strip(), "git_dirty": "unknown (git status failed)"}
        return {"git_commit": commit.stdout.strip(), "git_dirty": "true" if status.stdout.strip() else "false"}
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "", "git_dirty": "unknown (git not available)"}


class McapRecorder:
    """A `gaps.events.Recorder` writing `path` (refuses to overwrite unless force=True).

    compression: chunk compression (zstd, lz4, none); record_batches: which iterations keep their
    batch (all, searches: only those where a split search ran, none); fsync: "close" (the file and its folder
    are fsynced when the run's start is published and at close) or "iteration" (also after
    every chunk); background: compress and write on a thread (False: in the caller's thread,
    each chunk on disk before `record` returns); output: an `OutputFile` to write into instead
    of creating one for `path` (e.g. a replacement of an existing record), published after the
    run's start unless publish=False (the owner publishes it then).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        force: bool = False,
        record_dtype: str = "float64",
        compression: str = "zstd",
        command_line: list[str] | None = None,
        record_batches: str = "all",
        fsync: str = "close",
        background: bool = False,
        output: OutputFile | None = None,
        publish: bool = True,
    ) -> None:
        if record_dtype not in RECORD_DTYPES:
            raise ValueError(f"record dtype must be one of {', '.join(RECORD_DTYPES)}; got {record_dtype!r}")
        if record_batches not in RECORD_BATCHES:
            raise ValueError(f"record batches must be one of {', '.join(RECORD_BATCHES)}; got {record_batches!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}; got {compression!r}")
        if fsync not in FSYNC_POLICIES:
            raise ValueError(f"fsync must be one of {', '.join(FSYNC_POLICIES)}; got {fsync!r}")
        self.path = Path(path)
        self.output = output if output is not None else OutputFile.create(self.path, force=force)
        self.record_dtype = record_dtype
        self.compression = compression
        self.record_batches = record_batches
        self._searched = False  # a split search ran in the current iteration
        self._iteration_open = False  # messages of an iteration not yet complete are pending
        self._seed = 0
        self._dtype = RECORD_DTYPES[record_dtype]
        self._command_line = list(sys.argv if command_line is None else command_line)
        self._fsync_every_chunk = fsync == "iteration"
        self._publish = publish
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._t0 = time.monotonic()
        self.identity = ""  # the record's identity (`schema.record_identity`), once the run's start is written
        self._pending_partition = None  # split applied during the current iteration
        self._started: RunStarted | None = None
        # (iteration, event, partition after it, splits so far) of the last two iterations handed over
        self._recent: deque = deque(maxlen=2)
        self._splits = 0
        # --record-batches searches with --split-window K > 1: the last K - 1 batches not written
        # with their iteration, which a pooled search may still use (then written on /split/batch)
        self._unwritten: deque = deque(maxlen=0)
        self._closed = False
        self.failure: RecordingWriteError | None = None
        self._writer = ChunkWriter(self.output, compression, background=background)
        try:
            self._writer.start(profile=PROFILE, library=f"gaps-toolkit {package_versions()['gaps-toolkit']}")
        except OSError as e:
            self.discard()
            self._fail(e)

    @property
    def iterations_written(self) -> int:
        """Complete iterations on disk (after close(): in the file)."""
        return 0 if self._writer.last_mark is None else self._writer.last_mark + 1

    # -- low level --------------------------------------------------------------------------

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            kind = TOPICS[topic]
            if kind not in self._schemas:
                self._schemas[kind] = register_schema(self._writer, CLASSES[kind])
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", self._schemas[kind])
        return self._channels[topic]

    def _write(self, topic: str, message, iteration: int) -> None:
        self._writer.add_message(self._channel(topic), log_time(iteration), message.SerializeToString(deterministic=True))

    def _wall_clock(self, event: str, iteration: int, at: int) -> int:
        now = time.time_ns()
        msg = CLASSES["WallClock"](event=event, iteration=iteration, unix_time_ns=now, elapsed_s=time.monotonic() - self._t0)
        self._write(WALL_CLOCK_TOPIC, msg, at)
        return now

    def _fail(self, error: OSError) -> NoReturn:
        finished = self._writer.finished
        self.failure = RecordingWriteError(self.path, error, self.iterations_written, self.output.published, finished)
        raise self.failure from None

    # -- Recorder protocol ------------------------------------------------------------------

    @property
    def _broken(self) -> bool:
        """A write failed or was interrupted: the file is left as it is (complete chunks, maybe a cut one)."""
        error = self._writer.error
        return self.failure is not None or (error is not None and not isinstance(error, OSError))

    def record(self, event: Event) -> None:
        if self._closed or self._broken:
            return
        try:
            if isinstance(event, RunStarted):
                self._run_started(event)
            elif isinstance(event, SplitSearched):
                self._searched = self._iteration_open = True
                if event.result.pool is not None:
                    self._write_pooled_batches(event)
                self._write("/split/search", codec.encode_split_search(event), event.iteration)
            elif isinstance(event, SplitApplied):
                self._pending_partition, self._iteration_open = event, True
                self._write("/split/applied", codec.encode_split_applied(event), event.iteration)
            elif isinstance(event, IterationDone):
                self._iteration_done(event)
            elif isinstance(event, RunEvaluated):
                self._write("/run/evaluation", codec.encode_run_evaluation(event, self._seed), event.iterations)
            elif isinstance(event, RunFinished):
                self._run_finished(event)
        except OutputExists:
            raise
        except OSError as e:
            self._fail(e)

    def _write_pooled_batches(self, e: SplitSearched) -> None:
        """The earlier batches a pooled search looked at that their own iterations did not keep
        (--record-batches searches), on /split/batch in the searching iteration's chunk, once: every
        batch of the available window, also those its ESS floor left out (re-deriving that
        decision needs their weights)."""
        available = len(e.result.pool.window_ess)
        wanted = set(range(e.iteration - available + 1, e.iteration))
        for j, batch in [entry for entry in self._unwritten if entry[0] in wanted]:
            self._write("/split/batch", codec.encode_batch(j, batch, self._dtype), e.iteration)
        self._unwritten = deque((entry for entry in self._unwritten if entry[0] not in wanted),
                                maxlen=self._unwritten.maxlen)

    def remember_batches(self, batches: list[tuple[int, object]]) -> None:
        """Batches of earlier iterations, not written, that a pooled search may still use."""
        if self._unwritten.maxlen:
            self._unwritten.extend(batches)

    def _run_started(self, e: RunStarted) -> None:
        self._started = e
        self._keep_window(e)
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
        self.identity = record_identity(self._wall_clock("start", -1, -1))
        self._writer.end_chunk()
        self._writer.wait()  # the run's start is on disk: only now does the file appear at `path`
        if self._publish:
            self.output.publish()

    def _write_metadata(self, run: dict[str, str], seed: int) -> None:
        self._seed = seed
        self._writer.add_metadata("gaps.run", run)
        self._writer.add_metadata("gaps.versions", package_versions())
        self._writer.add_metadata("gaps.platform", describe_platform())  # where the numbers were computed

    def _keep_window(self, e: RunStarted) -> None:
        if self.record_batches == "searches" and e.config.algo == "gaps" and e.config.split_window > 1:
            self._unwritten = deque(maxlen=e.config.split_window - 1)

    def _iteration_done(self, e: IterationDone) -> None:
        keep_batch = self.record_batches == "all" or (self.record_batches == "searches" and self._searched)
        self._searched = False
        if not keep_batch and self._unwritten.maxlen:
            self._unwritten.append((e.iteration, e.batch))
        for topic, msg in codec.encode_iteration(e, self._dtype, with_batch=keep_batch).items():
            self._write(topic, msg, e.iteration)
        partition = self._recent[-1][2] if self._recent else (self._started.partition if self._started else None)
        if self._pending_partition is not None:
            split = self._pending_partition
            snapshot = codec.encode_partition_snapshot(e.iteration + 1, split.new_epoch, split.partition, e.params_after)
            self._write("/partition", snapshot, e.iteration)
            self._pending_partition = None
            partition = split.partition
            self._splits += 1
        self._wall_clock("iteration", e.iteration, e.iteration)
        self._recent.append((e.iteration, e, partition, self._splits))
        self._writer.end_chunk(mark=e.iteration)  # one chunk per iteration
        self._iteration_open = False
        if self._fsync_every_chunk:
            self._writer.sync()

    def _run_finished(self, e: RunFinished) -> None:
        if self._iteration_open:
            self._writer.discard_chunk()  # messages of an iteration that did not complete
            self._pending_partition, self._iteration_open = None, False
        self._writer.wait()
        e = self._as_recorded(e)
        self._write("/run/finished", codec.encode_run_finished(e), e.iterations)
        self._wall_clock("finish", e.iterations, e.iterations)
        self._writer.end_chunk()
        self._writer.wait()  # the end of the run is on disk even if close() is never called

    def _as_recorded(self, e: RunFinished) -> RunFinished:
        """`e`, made to describe the file: the iterations it holds and the policy after the last of them."""
        n = self.iterations_written
        if n == e.iterations:
            return e
        last = next((r for r in self._recent if r[0] == n - 1), None)
        note = f"the record holds {n} complete iterations; training had reached {e.iterations}"
        if last is None and n > 0:  # a continued record, cut in its first continued iteration: only the count is known
            return replace(e, iterations=n, message=f"{e.message}; {note}" if e.message else note)
        if last is None:
            params = self._started.initial_params if self._started else e.final_params
            partition, splits, final_J = (self._started.partition if self._started else None), 0, math.nan
        else:
            _, done, partition, splits = last
            params, final_J = done.params_after, done.J
        return replace(e, iterations=n, n_splits=splits, final_params=params, partition=partition, final_J=final_J,
                       message=f"{e.message}; {note}" if e.message else note)

    def close(self) -> None:
        """Write the summary and footer, fsync, release the file. Raises RecordingWriteError if that fails."""
        if self._closed:
            return
        self._closed = True
        try:
            if not self._broken:
                try:
                    self._writer.end_chunk()  # anything recorded after the run's end (none today)
                    self._writer.finish()
                except OSError as e:
                    self._fail(e)
        finally:
            self._writer.stop()
            try:
                self.output.close()
            except OSError as e:
                if self.failure is None:
                    self._fail(e)

    # -- continuing a record (gaps resume) --------------------------------------------------

    @classmethod
    def continuing(cls, path: str | os.PathLike, *, seed: int, record_dtype: str = "float64",
                   compression: str = "zstd", record_batches: str = "all", output: OutputFile) -> "McapRecorder":
        """A recorder for a record that continues another one (`replay.resume`), into `output`
        (the owner publishes it, once the copy holds every iteration of the original).

        The caller copies the original's messages with `copy_message` / `end_chunk`, writes the
        metadata with `write_run_metadata`, then feeds the continued run's events to `record`
        as usual (RunStarted excluded: it is among the copied messages).
        """
        recorder = cls(path, record_dtype=record_dtype, compression=compression, record_batches=record_batches,
                       output=output, publish=False)
        recorder._seed = seed
        return recorder

    def continue_window(self, started: RunStarted, batches: list[tuple[int, object]]) -> None:
        """A continued record (its RunStarted is among the copied messages): the batches of the
        convergence window that `replay.resume` rebuilt, which a pooled search may still use."""
        self._keep_window(started)
        self.remember_batches(batches)

    def write_run_metadata(self, run: dict[str, str]) -> None:
        """The `gaps.run` and `gaps.versions` metadata records (of a continued record)."""
        self._write_metadata(run, self._seed)

    @property
    def file(self) -> OutputFile:
        """The file being written (its fileno() is the open file)."""
        return self.output

    def sync(self) -> None:
        """Everything handed over so far, on disk (fsync)."""
        self._writer.wait()
        self.output.sync()

    def copy_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record of the original as it stands."""
        self._writer.add_metadata(name, data)

    def copy_message(self, topic: str, log_time: int, publish_time: int, data: bytes) -> None:
        """Write an already-serialized message of `topic` as it stands (times and bytes kept)."""
        self._writer.add_message(self._channel(topic), log_time, data, publish_time)

    def end_chunk(self, completed_iterations: int | None = None) -> None:
        """Close the current chunk (one per iteration, as in a live run); `completed_iterations`
        is then what the file holds (`iterations_written`)."""
        self._writer.end_chunk(mark=None if not completed_iterations else completed_iterations - 1)
        self._writer.wait()

    def discard(self) -> None:
        """Give up before the run started: nothing appears at `path` (an existing file stays as it was)."""
        self._closed = True
        self._writer.stop()
        self.output.close()


def default_recording_path(config, folder: str | os.PathLike = "recordings") -> Path:
    """recordings/<env>-<algo>-seed<seed>-<UTC time>.mcap"""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path(folder) / f"{config.env}-{config.algo}-seed{config.seed}-{stamp}.mcap"
