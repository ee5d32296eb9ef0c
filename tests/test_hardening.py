"""Issue 14, the outside reliability audit: one test (or a few) per item.

Full disks are made by a small tmpfs where this process may mount one (a private mount
namespace, `unshare -rm`) and by RLIMIT_FSIZE otherwise (writes past the limit fail with EFBIG,
SIGXFSZ ignored); signals and concurrent writers by subprocesses.
"""

from __future__ import annotations

import errno
import io
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
import lz4.frame
import zstandard
from conftest import assert_same, wait_for_iterations
from mcap.reader import SeekingReader
from mcap.records import Chunk, Header, Message
from mcap.stream_reader import StreamReader

from gaps import Config, ConfigError, ListRecorder, train
from gaps.config import LIMITS
from gaps.events import IterationDone, RunFinished, SplitSearched, Tee
from recorders.mcap_reader import MAGIC, RecordingError, _chunk_records, read_recording
from recorders.mcap_recorder import McapRecorder
from recorders.rerun_recorder import RerunRecorder
from recorders.rerun_view import resolve_rrd, rerun_cli, rrd_is_complete, to_rerun
from recorders.schema import FormatError
from replay.cli import StopRequest, main
from replay.diff import diff

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
ENV = {**os.environ, "PYTHONPATH": str(REPO), "CI": "1"}
GAPS = [sys.executable, "-m", "replay.cli"]
LONG_RUN = ["train", "--env", "lqr2d", "--iterations", "1000000", "--quiet", "--record-batches", "none"]  # small files: cheap to poll


def gaps(*args, cwd=None, timeout=120, preexec_fn=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*GAPS, *args], capture_output=True, text=True, timeout=timeout, env=ENV, cwd=cwd,
                          preexec_fn=preexec_fn, **kw)


def start(*args, cwd=None, preexec_fn=None) -> subprocess.Popen:
    return subprocess.Popen([*GAPS, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            cwd=cwd, preexec_fn=preexec_fn)


def error_lines(stderr: str) -> list[str]:
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    return [line for line in stderr.splitlines() if "error" in line]


def exit_code(argv: list[str]) -> int:
    """replay.cli.main(argv), with argparse's own exits (SystemExit) as return codes."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code



def summary_agrees_with_the_file(path: Path) -> int:
    """The summary's statistics and chunk index equal what a front-to-back read finds; returns the iterations."""
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
        f.seek(0)
        chunks = [r for r in StreamReader(f, validate_crcs=True, emit_chunks=True).records if isinstance(r, Chunk)]
    messages = [m for c in chunks for m in _chunk_records(c, "chunk") if isinstance(m, Message)]
    stats = summary.statistics
    assert stats.message_count == len(messages) and stats.chunk_count == len(chunks) == len(summary.chunk_indexes)
    per_channel: dict[int, int] = {}
    for m in messages:
        per_channel[m.channel_id] = per_channel.get(m.channel_id, 0) + 1
    assert dict(stats.channel_message_counts) == per_channel
    rec = read_recording(path)
    finished = rec.of(RunFinished)
    assert rec.complete and len(finished) == 1 and finished[0].iterations == len(rec.iterations)
    if rec.iterations:
        np.testing.assert_array_equal(finished[0].final_params, rec.iterations[-1].params_after)
    return len(rec.iterations)


def fsize_limit(limit: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def can_mount_tmpfs() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt 2>/dev/null || "
                            "mount -t tmpfs -o size=64k tmpfs /tmp"], capture_output=True, timeout=30)
    return probe.returncode == 0


# -- 1. decompression bombs ------------------------------------------------------------------------

def bomb(inflates_to: int, declares: int = 1 << 20) -> bytes:
    """A chunk that declares `declares` bytes but inflates to `inflates_to` (its zstd frame says so too)."""
    sink = io.BytesIO()
    with zstandard.ZstdCompressor(level=1).stream_writer(sink, size=inflates_to, closefd=False) as w:
        block = bytes(1 << 20)
        for _ in range(inflates_to >> 20):
            w.write(block)
    frame = sink.getvalue()

    def record(r) -> bytes:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        r.write(b)
        return b.end()

    chunk = Chunk(compression="zstd", data=frame, message_start_time=0, message_end_time=0,
                  uncompressed_size=declares, uncompressed_crc=1)
    return MAGIC + record(Header("gaps", "crafted")) + record(chunk)


@pytest.fixture(scope="module")
def bombs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bombs")
    paths = []
    for name, size in (("small.mcap", 200 << 20), ("large.mcap", 1 << 30)):
        (folder / name).write_bytes(bomb(size))
        paths.append(folder / name)
    return paths


def test_decompression_bomb_is_refused_fast_and_small(bombs):
    for path in bombs:
        assert path.stat().st_size < 64_000  # crafted in a few KB
        tracemalloc.start()
        t0 = time.perf_counter()
        with pytest.raises(RecordingError, match="inflates to more bytes but declares"):
            read_recording(path)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert elapsed < 1.0 and peak < 8 << 20, (elapsed, peak)


def test_bomb_checks_hold_for_every_codec():
    for compression, data in (("zstd", zstandard.compress(bytes(10 << 20))), ("lz4", lz4.frame.compress(bytes(10 << 20))),
                              ("", bytes(100))):
        chunk = Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0,
                      uncompressed_size=1000, uncompressed_crc=1)
        with pytest.raises(FormatError, match="inflates to"):
            _chunk_records(chunk, "chunk")


def test_cli_refuses_a_bomb_in_one_line(bombs, capsys):
    assert main(["replay", "info", str(bombs[1])]) == 2
    err = capsys.readouterr().err
    assert len(error_lines(err)) == 1 and "inflates" in err


# -- 2. summary and footer corruption: every subcommand refuses ----------------------------------

REPLAY_COMMANDS = [
    ["info"], ["policy", "--iteration", "0"], ["recheck"], ["whatif", "--search", "0"],
    ["evaluate", "--iteration", "0", "--episodes", "2", "--seed", "0"], ["to-rerun", "-o", "{out}"], ["diff", "{other}"],
]


def _damaged(tmp_path: Path, where: str) -> Path:
    data = bytearray(SAMPLE.read_bytes())
    summary_start = struct.unpack("<Q", data[-8 - 4 - 8 - 8:-8 - 4 - 8])[0]
    at = summary_start + 40 if where == "summary" else len(data) - 8 - 2  # inside the footer's CRC field
    data[at] ^= 0x01
    path = tmp_path / f"{where}.mcap"
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("where", ["summary", "footer-crc"])
def test_every_subcommand_refuses_a_damaged_summary(tmp_path, capsys, where):
    damaged = _damaged(tmp_path, where)
    for command in REPLAY_COMMANDS:
        args = ["replay", command[0], str(damaged)] + [a.format(out=tmp_path / "v.rrd", other=SAMPLE) for a in command[1:]]
        assert main(args) == 2, args
        out = capsys.readouterr()
        lines = error_lines(out.err)
        assert len(lines) == 1 and "CRC check failed in the summary" in lines[0], (args, out.err)
    assert not (tmp_path / "v.rrd").exists()


# -- 3. values the record cannot hold ------------------------------------------------------------

def test_every_limit_is_checked_before_anything_is_written(tmp_path, monkeypatch, capsys):
    for name, (limit, _) in LIMITS.items():
        with pytest.raises(ConfigError, match=f"{name} must be <= {limit}"):
            Config(**{name: limit + 1}).validate()
    monkeypatch.chdir(tmp_path)
    for flag, value in (("--seed", str(2**64)), ("--min-angles", str(2**32)), ("--candidates", str(2**32)),
                        ("--iterations", str(2**32)), ("--threads", "100000"), ("--seed", "1e30")):
        assert exit_code(["train", flag, value, "--iterations", "3", "--out", "o"] if flag != "--iterations"
                         else ["train", flag, value, "--out", "o"]) == 2
        assert len(error_lines(capsys.readouterr().err)) == 1
    assert list(tmp_path.iterdir()) == []


def test_the_largest_values_are_recorded_and_read_back(tmp_path):
    seed_max = Config(env="lqr1d", iterations=3, seed=LIMITS["seed"][0])
    recorders = Tee(McapRecorder(tmp_path / "s.mcap"), RerunRecorder(tmp_path / "s.rrd"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. the view failing to convert a value
        train(seed_max, recorders)
        recorders.close()
    assert read_recording(tmp_path / "s.mcap").events[0].config.seed == 2**63 - 1
    assert rrd_is_complete(tmp_path / "s.rrd")
    angles = Config(env="lqr1d", iterations=12, min_angles=2**32 - 1, max_epoch_iterations=5)
    rec = McapRecorder(tmp_path / "a.mcap")
    train(angles, rec)
    rec.close()
    searches = read_recording(tmp_path / "a.mcap").of(SplitSearched)
    assert searches and all(s.settings.min_angles == 2**32 - 1 for s in searches)


# -- 4. bad --out --------------------------------------------------------------------------------

@pytest.mark.parametrize("out", ["", ".", "/", "..", "runs/", "x" * 300])
def test_bad_out_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, out):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--iterations", "2", "--quiet", "--out", out]) == 2
    assert len(error_lines(capsys.readouterr().err)) == 1
    assert list(tmp_path.iterdir()) == []


# -- 5. closed pipes and non-regular files -------------------------------------------------------

def test_closed_pipe_exits_quietly():
    child = subprocess.Popen([*GAPS, "replay", "info", str(SAMPLE), "--json"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, env=ENV)
    child.stdout.close()  # the reader is gone before a byte is written (like `| true`)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 128 + signal.SIGPIPE and err == b"", err


def test_fifo_and_stdin_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "run.mcap"
    os.mkfifo(fifo)  # no writer: opening it for reading the ordinary way blocks forever
    done = gaps("replay", "info", str(fifo), timeout=60)
    assert done.returncode == 2 and error_lines(done.stderr) == [f"gaps replay: error: {fifo}: a FIFO; a recording is a regular .mcap file"]
    done = gaps("replay", "info", "/dev/stdin", input="", timeout=60)
    assert done.returncode == 2 and len(error_lines(done.stderr)) == 1 and "regular" in done.stderr


# -- 6. full disk --------------------------------------------------------------------------------

def _check_full_disk(folder: Path, result: subprocess.CompletedProcess, named: str | None = None) -> None:
    assert result.returncode == 74, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1
    run = folder / "run.mcap"
    n = len(read_recording(run).iterations)
    assert f"cannot write {named or run}:" in lines[0], lines
    assert n > 0 and f"holds iterations 0..{n - 1} ({n} complete)" in lines[0], lines
    assert not list(folder.glob("*.tmp")) and not list(folder.glob(".*.tmp"))
    # Kept and resumable: the recovered iterations are those of an uninterrupted run.
    reference = ListRecorder()
    train(Config(env="lqr1d", iterations=n, seed=0), reference)
    for a, b in zip(reference.of(IterationDone), read_recording(run).iterations):
        assert_same(a, b, f"iteration {a.iteration}")


def test_full_disk_by_file_size_limit(tmp_path):
    result = gaps("train", "--iterations", "3000", "--quiet", "--out", str(tmp_path / "run"),
                  preexec_fn=fsize_limit(1 << 20))
    _check_full_disk(tmp_path, result)


@pytest.mark.skipif(not can_mount_tmpfs(), reason="cannot mount a tmpfs here (no unshare or no user namespaces)")
def test_full_disk_on_a_small_tmpfs(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=2m tmpfs {mnt} && cd {mnt} && "
              f"{' '.join(GAPS)} train --iterations 3000 --quiet --out run; echo \"rc=$?\"; "
              f"{sys.executable} -c 'import shutil, sys; shutil.copytree(sys.argv[1], sys.argv[2])' {mnt} {tmp_path / 'copy'}")
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, env=ENV, timeout=180)
    assert "rc=74" in done.stdout, done.stdout + done.stderr
    assert "No space left on device" in done.stderr
    _check_full_disk(tmp_path / "copy", subprocess.CompletedProcess([], 74, "", done.stderr), named="run.mcap")


def test_already_full_disk_leaves_no_file(tmp_path):
    result = gaps("train", "--iterations", "5", "--quiet", "--out", str(tmp_path / "run"), preexec_fn=fsize_limit(0))
    assert result.returncode == 74 and "nothing was written" in result.stderr
    assert len(error_lines(result.stderr)) == 1
    assert list(tmp_path.iterdir()) == []


# -- 7. to-rerun never reports a truncated write -------------------------------------------------

def test_to_rerun_on_a_full_disk_writes_nothing_and_says_so(tmp_path):
    out = tmp_path / "view.rrd"
    result = gaps("replay", "to-rerun", str(SAMPLE), "-o", str(out), preexec_fn=fsize_limit(100_000))
    assert result.returncode == 74 and "wrote" not in result.stdout
    assert len(error_lines(result.stderr)) == 1 and "nothing was written" in result.stderr
    assert list(tmp_path.iterdir()) == []
    out.write_bytes(b"an older view")
    result = gaps("replay", "to-rerun", str(SAMPLE), "-o", str(out), "--force", preexec_fn=fsize_limit(100_000))
    assert result.returncode == 74 and out.read_bytes() == b"an older view"  # the old file is untouched
    to_rerun(SAMPLE, out, force=True)
    assert rrd_is_complete(out)


def test_a_rerun_flush_that_times_out_writes_nothing(tmp_path, monkeypatch):
    from recorders import rerun_native

    def stuck(self, *, flush=True, timeout=float("inf")):
        raise RuntimeError(f"flush timed out after {timeout} s")

    monkeypatch.setattr(rerun_native.Stream, "read", stuck)
    with pytest.raises(OSError) as info:
        to_rerun(SAMPLE, tmp_path / "v.rrd")
    assert info.value.errno == errno.ETIMEDOUT and "nothing was written" in info.value.strerror
    assert list(tmp_path.iterdir()) == []


# -- 8. two writers, one file --------------------------------------------------------------------

def test_a_second_writer_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / "x"
    first = start(*LONG_RUN, "--out", str(out))
    try:
        wait_for_iterations(tmp_path / "x.mcap", 5)
        second = gaps("train", "--iterations", "3", "--quiet", "--force", "--out", str(out))
        assert second.returncode == 2
        assert error_lines(second.stderr) == [f"gaps train: error: {out}.mcap is being written by another process; "
                                              "refusing to replace it"]
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=60)
    finally:
        first.kill()
    assert first.returncode == 130, err
    summary_agrees_with_the_file(tmp_path / "x.mcap")
    assert not list(tmp_path.glob(".*.tmp"))


def test_two_forced_writers_at_once_one_is_refused(tmp_path):
    out = tmp_path / "y"
    (tmp_path / "y.mcap").write_bytes(b"an old run")
    a, b = start(*LONG_RUN, "--no-rerun", "--force", "--out", str(out)), start(*LONG_RUN, "--no-rerun", "--force", "--out", str(out))
    try:
        deadline = time.monotonic() + 60
        while a.poll() is None and b.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        refused, running = (a, b) if a.poll() is not None else (b, a)
        assert refused.wait(timeout=10) == 2
        assert "being written by another process" in refused.stderr.read()
        wait_for_iterations(tmp_path / "y.mcap", 3)
        running.send_signal(signal.SIGTERM)
        assert running.wait(timeout=60) == 143
    finally:
        for p in (a, b):
            p.kill()
            p.communicate(timeout=30)  # (and closes its pipes: no ResourceWarning)
    summary_agrees_with_the_file(tmp_path / "y.mcap")


# -- 9. signals ----------------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_finish_the_iteration_and_the_files(tmp_path, sig):
    """Sent to the whole process group, as batch schedulers and terminals do (the view writer too)."""
    out = tmp_path / "s"
    proc = subprocess.Popen([*GAPS, *LONG_RUN, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV, start_new_session=True)
    try:
        wait_for_iterations(tmp_path / "s.mcap", 5)
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err
    error_lines(err)
    n = summary_agrees_with_the_file(tmp_path / "s.mcap")
    assert read_recording(tmp_path / "s.mcap").of(RunFinished)[0].reason == "interrupted"
    assert f"interrupted after {n} complete iterations" in err
    verify = subprocess.run([rerun_cli(), "rrd", "verify", str(tmp_path / "s.rrd")], capture_output=True, text=True,
                            env=ENV, timeout=120)
    assert verify.returncode == 0, verify.stderr[-2000:]


def test_ctrl_c_during_start_up_prints_no_traceback(tmp_path):
    script = Path(sys.executable).parent / "gaps"
    commands = [GAPS] + ([[str(script)]] if script.exists() else [])
    for i, command in enumerate(commands):
        for delay in (0.3, 0.8):
            proc = subprocess.Popen([*command, "train", "--iterations", "5", "--out", str(tmp_path / f"r{i}-{delay}")],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
            time.sleep(delay)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
            assert "Traceback" not in err, (command, delay, err)
            assert proc.returncode in (130, -signal.SIGINT, 0), (proc.returncode, err)


# -- 10. double Ctrl-C: summary, closing message and printout agree with the file ----------------

def test_double_ctrl_c_leaves_a_file_that_agrees_with_itself_and_the_printout(tmp_path):
    for trial, gap in enumerate((0.0, 0.05)):
        out = tmp_path / f"d{trial}"
        proc = start(*LONG_RUN, "--out", str(out))
        try:
            wait_for_iterations(tmp_path / f"d{trial}.mcap", 3 + trial)
            proc.send_signal(signal.SIGINT)
            time.sleep(gap)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
        assert proc.returncode == 130, err
        error_lines(err)
        n = summary_agrees_with_the_file(tmp_path / f"d{trial}.mcap")
        assert f"interrupted after {n} complete iterations" in err


def test_stop_now_never_lands_inside_a_recorder_call():
    class Recorder:
        def __init__(self):
            self.calls = self.finished = 0

        def record(self, event):
            self.calls += 1
            os.kill(os.getpid(), signal.SIGINT)  # stop requested
            os.kill(os.getpid(), signal.SIGINT)  # stop now: deferred until this call returns
            for _ in range(1000):
                pass
            self.finished += 1

        def close(self):
            pass

    inner = Recorder()
    with StopRequest() as stop:
        guarded = stop.guard(inner)
        with pytest.raises(KeyboardInterrupt):
            guarded.record("event")
    assert inner.calls == inner.finished == 1 and stop.signum == signal.SIGINT and stop.exit_code == 130


def test_run_finished_describes_the_file_and_half_iterations_are_dropped(tmp_path):
    events = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=14, seed=0, max_epoch_iterations=5), events)
    searches = events.of(SplitSearched)
    cut = searches[-1].iteration  # the run is cut during this iteration's expansion
    path = tmp_path / "cut.mcap"
    rec = McapRecorder(path, command_line=["t"])
    for e in events.events:
        if isinstance(e, IterationDone) and e.iteration == cut:
            break
        rec.record(e)
    # train() counted the iteration before its IterationDone was recorded (a second Ctrl-C there):
    claimed = events.of(RunFinished)[0]
    rec.record(RunFinished("interrupted", cut + 1, claimed.n_splits, "", claimed.final_params, claimed.partition,
                           claimed.final_J, f"interrupted during iteration {cut}"))
    rec.close()
    recorded = read_recording(path)
    finished = recorded.of(RunFinished)[0]
    assert len(recorded.iterations) == finished.iterations == cut
    assert "the record holds" in finished.message
    assert_same(finished.final_params, recorded.iterations[-1].params_after)
    assert all(s.iteration < cut for s in recorded.of(SplitSearched))  # the cut iteration's searches are not there
    summary_agrees_with_the_file(path)


# -- 11. the .rrd after a crash ------------------------------------------------------------------

def test_after_kill_9_the_view_is_complete_or_rebuilt(tmp_path):
    """kill -9 of `gaps train`: its view writer (a child process) sees its input end and finishes the
    .rrd from what it got, which lags the record by at most one iteration; without it (no .rrd at
    all, e.g. the whole process group killed), `gaps view` rebuilds the view from the record."""
    import rerun.chunk as rc

    out = tmp_path / "k"
    proc = start(*LONG_RUN, "--out", str(out))
    try:
        wait_for_iterations(tmp_path / "k.mcap", 5)
    finally:
        proc.kill()
        proc.communicate(timeout=30)  # (and closes its pipes: no ResourceWarning)
    rrd, deadline = tmp_path / "k.rrd", time.monotonic() + 60
    while not (rrd.exists() and not list(tmp_path.glob(".*.tmp"))) and time.monotonic() < deadline:
        time.sleep(0.1)  # the writer finishes on its own
    n = len(read_recording(tmp_path / "k.mcap").iterations)
    assert rrd_is_complete(rrd) and sorted(p.name for p in tmp_path.iterdir()) == ["k.mcap", "k.rrd"]
    rows = rc.RrdReader(rrd).store().stream().collect().reader("iteration", contents="/metrics/J").to_arrow_table()
    assert n - 1 <= rows.num_rows <= n
    rrd.unlink()
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    rebuilt = resolve_rrd(tmp_path / "k.mcap", scratch)
    assert rebuilt.parent == scratch and rrd_is_complete(rebuilt)


def test_a_view_is_current_by_content_not_by_mtime(tmp_path):
    mcap, rrd = tmp_path / "v.mcap", tmp_path / "v.rrd"
    shutil.copy(SAMPLE, mcap)
    to_rerun(mcap, rrd)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    notes: list[str] = []
    assert resolve_rrd(mcap, scratch, notes) == rrd and resolve_rrd(rrd, scratch, notes) == rrd and not notes
    os.utime(mcap, ns=(time.time_ns(), rrd.stat().st_mtime_ns + 10**9))  # a newer record file, the same content
    assert resolve_rrd(rrd, scratch, notes) == rrd and not notes
    # behind: a view of the record's first iterations (a resume killed while rebuilding it)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[: SAMPLE.stat().st_size // 2])
    n = len(read_recording(cut).iterations)
    to_rerun(cut, rrd, force=True)
    assert resolve_rrd(rrd, scratch, notes).parent == scratch
    assert f"shows {n} iterations; the record now holds 30" in notes[-1]
    assert len(read_recording(mcap).iterations) == 30
    # from another record (another run into the same name): rebuilt, whatever the times say
    other = tmp_path / "other.mcap"
    rec = McapRecorder(other)
    train(Config(env="lqr1d", algo="gaps", iterations=30, seed=0), rec)
    rec.close()
    to_rerun(other, rrd, force=True)
    os.utime(rrd, ns=(time.time_ns(), mcap.stat().st_mtime_ns + 10**9))
    assert resolve_rrd(mcap, scratch, notes).parent == scratch and "another record" in notes[-1]
    rrd.write_bytes(rrd.read_bytes()[:-100])  # cut short
    assert resolve_rrd(mcap, scratch, notes).parent == scratch and "incomplete" in notes[-1]


# -- 12. diff, chunking, fsync -------------------------------------------------------------------

def test_diff_does_not_count_threads(tmp_path, capsys):
    for name, threads in (("a", 1), ("b", 2)):
        rec = McapRecorder(tmp_path / f"{name}.mcap", command_line=[name])
        train(Config(env="lqr1d", iterations=5, seed=0, threads=threads), rec)
        rec.close()
    result = diff(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert result.identical and result.neutral_differences == {"threads": [1, 2]}
    assert main(["replay", "diff", str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap")]) == 0
    assert "threads: 1 vs 2 (cannot change results" in capsys.readouterr().out


class Slow:
    """Makes a run's iterations take `seconds` longer (as on a busy machine)."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def record(self, event) -> None:
        if isinstance(event, IterationDone):
            time.sleep(self.seconds)

    def close(self) -> None:
        pass


def test_rrd_compare_passes_on_two_identical_runs(tmp_path, flush_seconds=None):
    """Two runs of one command, one of them slow: chunks are cut by events, not by the clock
    (with a wall-clock flush, flush_seconds=1.0, the slow run's chunks differ and compare fails)."""
    for name, delay in (("one", 0.0), ("two", 0.06)):
        recorder = RerunRecorder(tmp_path / f"{name}.rrd", command_line=["gaps", "train", "--out", "run"],
                                 flush_seconds=flush_seconds)
        train(Config(env="lqr1d", iterations=40, seed=0), Tee(recorder, Slow(delay)))
        recorder.close()
    compare = subprocess.run([rerun_cli(), "rrd", "compare", "--unordered", str(tmp_path / "one.rrd"),
                              str(tmp_path / "two.rrd")], capture_output=True, text=True, env=ENV, timeout=120)
    assert compare.returncode == 0, compare.stderr[-3000:]


def test_fsync_at_close_and_optionally_per_iteration(tmp_path, monkeypatch):
    import recorders.output as output

    synced = []
    real = os.fsync
    monkeypatch.setattr(output.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    for policy, expected in (("close", 3), ("iteration", 3 + 6)):  # publish: file + folder; close: file
        synced.clear()
        rec = McapRecorder(tmp_path / f"{policy}.mcap", fsync=policy)
        train(Config(env="lqr1d", iterations=6, seed=0), rec)
        rec.close()
        assert len(synced) == expected, (policy, len(synced))
