"""The output primitive (recorders.output.OutputFile) and the MCAP chunk writer (recorders.mcap_writer)."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

import recorders.mcap_recorder as mcap_recorder
import recorders.mcap_writer as mcap_writer
from gaps import Config, ListRecorder, train
from gaps.events import IterationDone, RunFinished, SplitSearched
from recorders.mcap_reader import read_recording
from recorders.mcap_recorder import McapRecorder
from recorders.mcap_writer import ChunkWriter
from recorders.output import OutputBusy, OutputExists, OutputFile

REPO = Path(__file__).resolve().parent.parent


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# -- OutputFile ------------------------------------------------------------------------------------

def test_create_writes_beside_and_publishes_atomically(tmp_path):
    path = tmp_path / "run.mcap"
    out = OutputFile.create(path)
    out.write(b"hello ")
    assert not path.exists() and len(leftovers(tmp_path)) == 1  # beside the target, hidden
    out.publish()
    assert path.read_bytes() == b"hello " and leftovers(tmp_path) == []
    out.write(b"world")  # the same open file, now at path
    out.close()
    assert path.read_bytes() == b"hello world"
    with pytest.raises(OutputExists, match="exists; refusing"):
        OutputFile.create(path)


def test_never_published_leaves_nothing_and_the_original_untouched(tmp_path):
    path = tmp_path / "x"
    out = OutputFile.create(path)
    out.write(b"partial")
    out.close()
    assert not path.exists() and leftovers(tmp_path) == []
    path.write_bytes(b"precious")
    out = OutputFile.create(path, force=True)
    out.write(b"new")
    out.close()  # not published: the old file stays
    assert path.read_bytes() == b"precious" and leftovers(tmp_path) == []
    OutputFile.create(tmp_path / "nothing").close()  # nothing written: no file was ever created
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]


def test_replace_holds_the_original_reads_it_and_renames_over_it(tmp_path):
    path = tmp_path / "rec"
    path.write_bytes(b"old record")
    out = OutputFile.replace(path)
    assert out.original.read() == b"old record"  # readable (and locked) while the new one is written
    with pytest.raises(OutputBusy, match="being written by another process"):
        OutputFile.create(path, force=True)
    out.write(b"new record")
    reader = open(path, "rb")  # someone reading the old file...
    out.publish()
    assert reader.read() == b"old record" and path.read_bytes() == b"new record"  # ...keeps the old data
    reader.close()
    with pytest.raises(OutputBusy):  # the published file is held too
        OutputFile.replace(path)
    out.close()
    again = OutputFile.replace(path)  # released at close
    again.close()
    with pytest.raises(FileNotFoundError):
        OutputFile.replace(tmp_path / "missing")


def test_a_writer_that_renamed_meanwhile_is_not_overlooked(tmp_path, monkeypatch):
    """Between opening PATH and locking it, another writer may rename a new file over it: the lock
    then holds an unlinked file, and replace() must look again at what PATH is now."""
    import recorders.output as output

    path = tmp_path / "r"
    path.write_bytes(b"first")
    holder = OutputFile.replace(path)
    holder.write(b"second")
    real_lock, calls = output._lock, []

    def lock_after_a_rename(fd):
        if not calls:
            calls.append(fd)
            holder.publish()  # happens exactly between our open() and our flock()
        return real_lock(fd)

    monkeypatch.setattr(output, "_lock", lock_after_a_rename)
    with pytest.raises(OutputBusy):
        OutputFile.replace(path)  # the old inode was free, but PATH is now the holder's file
    holder.close()


def test_refuses_non_regular_files_and_names_too_long(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputExists, match="not a regular file"):
        OutputFile.create(fifo, force=True)  # and does not block on it
    with pytest.raises(OutputExists, match="a directory"):
        OutputFile.create(tmp_path, force=True)
    with pytest.raises(OSError) as info:
        OutputFile.create(tmp_path / ("n" * 300))
    assert info.value.errno == errno.ENAMETOOLONG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo"]


def test_lock_is_released_when_the_holder_dies(tmp_path):
    path = tmp_path / "held"
    path.write_bytes(b"x")
    code = (f"from recorders.output import OutputFile; o = OutputFile.replace({str(path)!r}); "
            "print('held', flush=True); import time; time.sleep(60)")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert child.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusy):
            OutputFile.replace(path)
    finally:
        child.kill()
        child.wait(timeout=10)
    OutputFile.replace(path).close()  # kill -9 left no stale lock


# -- ChunkWriter -----------------------------------------------------------------------------------

class LibraryWriter:
    """The ChunkWriter interface on top of mcap's own Writer (the reference for the bytes)."""

    def __init__(self, output, compression="zstd", *, background=True):
        self.output = output
        self._file = types.SimpleNamespace(write=output.write, flush=lambda: None, tell=lambda: output.position)
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._file, chunk_size=64 * 1024 * 1024, compression=kind, enable_crcs=True,
                         enable_data_crcs=True)
        self.last_mark, self.error, self.finished = None, None, False

    def start(self, profile, library):
        self._w.start(profile=profile, library=library)

    def add_metadata(self, name, data):
        self._w.add_metadata(name, data)

    def register_schema(self, name, encoding, data):
        return self._w.register_schema(name, encoding, data)

    def register_channel(self, topic, message_encoding, schema_id, metadata=None):
        return self._w.register_channel(topic, message_encoding, schema_id)

    def add_message(self, channel_id, log_time, data):
        self._w.add_message(channel_id, log_time=log_time, data=data, publish_time=log_time)

    def end_chunk(self, mark=None):
        self._w.flush()
        if mark is not None:
            self.last_mark = mark

    def discard_chunk(self):
        pass

    def wait(self):
        pass

    sync = stop = wait

    def finish(self):
        self._w.finish()


def _frozen_clock(monkeypatch):
    fake = types.SimpleNamespace(time_ns=lambda: 1_700_000_000_000_000_000, monotonic=lambda: 100.0,
                                 strftime=time.strftime, gmtime=time.gmtime)
    monkeypatch.setattr(mcap_recorder, "time", fake)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_chunk_writer_writes_the_bytes_of_the_mcap_library(tmp_path, monkeypatch, compression):
    """Same events, same clock: byte-identical files from ChunkWriter (background or not) and mcap.Writer."""
    _frozen_clock(monkeypatch)
    events = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=25, seed=3), events)
    assert events.of(SplitSearched)

    def write(name, **options):
        rec = McapRecorder(tmp_path / name, compression=compression, command_line=["t"], **options)
        for e in events.events:
            rec.record(e)
        rec.close()
        return (tmp_path / name).read_bytes()

    ours = write("ours.mcap")  # our levels: a valid file that reads back the same events
    assert [type(e) for e in read_recording(tmp_path / "ours.mcap").events] == [type(e) for e in events.events]
    monkeypatch.setattr(mcap_writer, "zstd_level", lambda size: 3)  # the library's level
    ours_background, ours_inline = write("bg.mcap", background=True), write("sync.mcap", background=False)
    monkeypatch.setattr(mcap_recorder, "ChunkWriter", LibraryWriter)
    library = write("lib.mcap")
    assert ours_background == ours_inline == library
    assert (ours == library) == (compression != "zstd")


def test_write_error_is_raised_once_and_the_file_stays_a_clean_prefix(tmp_path):
    """ENOSPC at a chosen byte, on the writer thread: the caller gets it with what the file holds."""
    full = tmp_path / "full.mcap"
    probe = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=12, seed=0), probe)
    for background in (True, False):
        full.unlink(missing_ok=True)
        rec = McapRecorder(full, command_line=["t"], background=background)
        budget = [200_000]  # bytes the "disk" takes (about 7 lqr1d iterations)
        real = rec.output.write

        def write(data, real=real, budget=budget):
            data = b"".join(data) if isinstance(data, list) else data
            if len(data) > budget[0]:
                real(bytes(data)[:budget[0]])
                budget[0] = 0
                raise OSError(errno.ENOSPC, "No space left on device")
            budget[0] -= len(data)
            real(data)

        rec.output.write = write
        with pytest.raises(mcap_recorder.RecordingWriteError) as info:
            for e in probe.events:
                rec.record(e)
        rec.record(probe.events[-1])  # after the error: ignored, no second traceback
        rec.close()  # no footer after a failure; releases the file
        n = info.value.iterations
        assert 0 < n < 12 and f"holds iterations 0..{n - 1} ({n} complete)" in str(info.value)
        assert "No space left on device" in str(info.value) and str(full) in str(info.value)
        recovered = read_recording(full)
        assert not recovered.complete and len(recovered.iterations) == n
        assert not recovered.of(RunFinished)


def test_writer_thread_leaves_at_most_one_chunk_in_flight(tmp_path):
    out = OutputFile.create(tmp_path / "f.mcap")
    writer = ChunkWriter(out, "zstd")
    writer.start("gaps", "test")
    sid = writer.register_schema("s", "protobuf", b"")
    cid = writer.register_channel("/t", "protobuf", sid)
    for k in range(50):
        writer.add_message(cid, k, os.urandom(20_000))
        writer.end_chunk(mark=k)
        assert writer.last_mark is None or writer.last_mark >= k - 1  # the previous chunk is on disk
    writer.finish()
    writer.stop()
    out.publish()
    out.close()
    assert writer.last_mark == 49 and writer.chunks_written == 50


def test_iterations_written_counts_only_what_is_on_disk(tmp_path):
    events = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=6, seed=0), events)
    rec = McapRecorder(tmp_path / "c.mcap", command_line=["t"])
    for e in events.events:
        rec.record(e)
        if isinstance(e, IterationDone):
            assert rec.iterations_written in (e.iteration, e.iteration + 1)
    rec.close()
    assert rec.iterations_written == 6


def test_publish_without_hard_links_still_never_overwrites(tmp_path, monkeypatch):
    import recorders.output as output

    def no_links(src, dst, **kw):  # (also the linkat that names an O_TMPFILE file)
        raise OSError(errno.EPERM, "hard links not supported here")

    monkeypatch.setattr(output.os, "link", no_links)
    path = tmp_path / "f"
    out = OutputFile.create(path)
    out.write(b"new")
    out.publish()  # falls back to check-then-rename
    out.close()
    assert path.read_bytes() == b"new" and leftovers(tmp_path) == []
    late = OutputFile.create(tmp_path / "g")
    late.write(b"mine")
    (tmp_path / "g").write_bytes(b"theirs")  # created by someone else meanwhile
    with pytest.raises(OutputExists, match="exists"):
        late.publish()
    late.close()
    assert (tmp_path / "g").read_bytes() == b"theirs" and leftovers(tmp_path) == []
