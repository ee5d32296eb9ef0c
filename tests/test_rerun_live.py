"""Live views (recorders.rerun_live, RecordFollower, RrdWriter(live=...)) and a view's currency by content.

A viewer here is `rerun --serve-grpc --save FILE` on 127.0.0.1: it receives what a live viewer would and
writes it to FILE, which the test reads back. No display and no browser needed (test_rerun_web.py looks
at the web viewer itself)."""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

os.environ.setdefault("CI", "1")

import pytest
import rerun.chunk as rc

from conftest import wait_for_iterations
from gaps import Config, train
from gaps.events import IterationDone, RunStarted
from recorders.mcap_reader import RecordFollower, read_recording
from recorders.rerun_live import follow, grpc_url
from recorders.rerun_recorder import RerunRecorder
from recorders.rerun_view import _free_port, rerun_cli, stale_reason, to_rerun

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
GAPS = [sys.executable, "-m", "replay.cli"]
ENV = {**os.environ, "CI": "1", "PYTHONPATH": str(REPO)}


class Sink:
    """A gRPC server on 127.0.0.1 that saves what it receives (stands in for a live viewer)."""

    def __init__(self, folder: Path) -> None:
        self.port = _free_port(0)
        self.url = grpc_url(self.port)
        self.saved = folder / f"received-{self.port}.rrd"
        self.process = subprocess.Popen([rerun_cli(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(self.port),
                                         "--save", str(self.saved)], stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, env=ENV)
        import socket

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.1)
        raise AssertionError("the gRPC sink did not start")

    def running(self) -> bool:
        return self.process.poll() is None

    web = False

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def rows(self, entity: str) -> list[int]:
        """The iterations the sink received for `entity`."""
        out = []
        with warnings.catch_warnings():  # (a stream being received has no footer yet)
            warnings.simplefilter("ignore")
            reader = rc.RrdReader(self.saved)
        for chunk in reader.stream():
            if chunk.entity_path == entity:
                out += [r for r in chunk.to_record_batch().to_pydict().get("iteration", [])]
        return sorted(out)


@pytest.fixture
def sink(tmp_path):
    s = Sink(tmp_path)
    yield s
    s.stop()


def received(sink: Sink, entity: str, n: int, timeout: float = 30.0) -> list[int]:
    deadline = time.monotonic() + timeout
    rows: list[int] = []
    while time.monotonic() < deadline:
        rows = sink.rows(entity) if sink.saved.exists() else []
        if len(rows) >= n:
            break
        time.sleep(0.3)
    return rows


def rows(rrd: Path) -> list:
    out = []
    for chunk in rc.RrdReader(rrd).stream():
        for r in chunk.to_record_batch().to_pylist():
            r.pop("rerun.controls.RowId")
            out.append((chunk.entity_path, repr(sorted(r.items()))))
    return sorted(out)


# -- the writer's live stream ----------------------------------------------------------------------

@pytest.mark.parametrize("background", [False, True])
def test_a_live_view_gets_every_iteration_and_the_file_is_as_without_it(tmp_path, sink, background):
    config = Config(env="lqr1d", algo="gaps", iterations=60, seed=0)
    live, plain = tmp_path / "live.rrd", tmp_path / "plain.rrd"
    train(config, RerunRecorder(live, metadata={}, record_identity="r", live=sink.url, background=background))
    train(config, RerunRecorder(plain, metadata={}, record_identity="r"))
    assert rows(live) == rows(plain)  # the file does not depend on the live stream
    assert received(sink, "/metrics/J", 60) == list(range(60))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = rc.RrdReader(sink.saved)
    assert reader.blueprints() and reader.recordings()[0].application_id == "gaps lqr1d gaps"
    # the state view reaches the viewer too (at most once per flush, and at the last iteration)
    assert received(sink, "/policy/curve", 1)[-1] == 59


def test_a_viewer_that_goes_away_changes_nothing(tmp_path, sink):
    out = tmp_path / "v.rrd"
    recorder = RerunRecorder(out, metadata={}, live=sink.url, background=True)
    sink.stop()  # gone before the run starts
    result = train(Config(env="lqr1d", algo="gaps", iterations=30, seed=0), recorder)
    assert recorder.error == "" and len(result.J) == 30
    assert len(rc.RrdReader(out).store().stream().filter(content="/metrics/J").collect().reader(
        "iteration", contents="/metrics/J").to_arrow_table()) == 30


# -- following a record ----------------------------------------------------------------------------

def test_the_follower_reads_what_is_complete_and_follows_a_replacement(tmp_path):
    data = SAMPLE.read_bytes()
    path = tmp_path / "f.mcap"
    path.write_bytes(data[:5000])
    follower = RecordFollower(path)
    seen = []
    for cut in range(5000, len(data) // 2, 7777):  # the file grows in odd pieces
        with open(path, "ab") as f:
            f.write(data[path.stat().st_size:cut])
        seen += follower.poll()
    iterations = [e.iteration for e in seen if isinstance(e, IterationDone)]
    assert isinstance(seen[0], RunStarted) and iterations == list(range(len(iterations))) and 0 < len(iterations) < 30
    # a resume renames a longer record over it: the follower goes on from where it was, nothing twice
    new = tmp_path / ".f.new"
    new.write_bytes(data)
    os.replace(new, path)
    seen += follower.poll()
    assert follower.replaced == 1 and follower.finished
    assert [e.iteration for e in seen if isinstance(e, IterationDone)] == list(range(30))
    assert sum(isinstance(e, RunStarted) for e in seen) == 1
    assert [type(e).__name__ for e in seen] == [type(e).__name__ for e in read_recording(SAMPLE).events]


def test_the_follower_sees_whether_a_writer_holds_the_record(tmp_path):
    path = tmp_path / "w.mcap"
    shutil.copy(SAMPLE, path)
    follower = RecordFollower(path)
    if follower.writer_alive() is None:
        pytest.skip("no /proc/locks here")
    assert follower.writer_alive() is False
    with open(path, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # as every writer of a record does
        assert follower.writer_alive() is True
    assert follower.writer_alive() is False


def test_follow_streams_a_record_being_written_and_says_when_it_ends(tmp_path, sink):
    out = tmp_path / "run"
    trainer = subprocess.Popen([*GAPS, "train", "--env", "lqr1d", "--iterations", "400", "--seed", "0", "--quiet",
                                "--no-rerun", "--out", str(out)], cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    log = tmp_path / "log.txt"
    try:
        with open(log, "w") as stream:
            code = follow(f"{out}.mcap", sink, stream=stream, stop_after=90, poll_seconds=0.1, until_finished=True)
    finally:
        trainer.wait(timeout=120)
    text = log.read_text()
    assert code == 0 and "the run finished (iterations) after 400 iterations" in text, text
    assert received(sink, "/metrics/J", 400) == list(range(400))


def test_follow_says_when_the_writer_died_and_keeps_the_view(tmp_path, sink):
    out = tmp_path / "run"
    trainer = subprocess.Popen([*GAPS, "train", "--env", "lqr1d", "--iterations", "1000000", "--seed", "0", "--quiet",
                                "--no-rerun", "--out", str(out)], cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    try:
        wait_for_iterations(Path(f"{out}.mcap"), 20)
    finally:
        trainer.kill()  # kill -9: no footer, no lock any more
        trainer.wait(timeout=30)
    n = len(read_recording(f"{out}.mcap").iterations)
    log = tmp_path / "log.txt"
    with open(log, "w") as stream:
        code = follow(f"{out}.mcap", sink, stream=stream, stop_after=60, poll_seconds=0.1, stall_seconds=1.0,
                      until_finished=True)
    text = log.read_text()
    assert code == 0 and f"stopped after {n} complete iterations" in text and "writer ended" in text, text
    assert received(sink, "/metrics/J", n) == list(range(n))


# -- the command line ------------------------------------------------------------------------------

def test_live_without_a_display_says_so_in_one_line_and_writes_nothing(tmp_path):
    env = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([*GAPS, "train", "--iterations", "5", "--live", "--out", str(tmp_path / "x")], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and list(tmp_path.iterdir()) == []
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "--live-web" in lines[0], done.stderr


def test_live_web_prints_the_page_serves_it_and_keeps_serving_until_ctrl_c(tmp_path):
    trainer = subprocess.Popen([*GAPS, "train", "--iterations", "50", "--quiet", "--live-web", "--out",
                                str(tmp_path / "x")], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        page = None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = trainer.stderr.readline()
            if "streaming live on 127.0.0.1: open http://127.0.0.1:" in line:
                page = line.split("open ", 1)[1].strip()
            if "the live view stays on" in line:
                break
        assert page is not None and page.startswith("http://127.0.0.1:")
        assert "Rerun" in urllib.request.urlopen(page, timeout=30).read().decode()  # the page, after the run
        assert trainer.poll() is None  # still serving
        assert (tmp_path / "x.rrd").is_file() and (tmp_path / "x.mcap").is_file()
    finally:
        trainer.send_signal(signal.SIGINT)
        code = trainer.wait(timeout=60)
    assert code == 0
    with pytest.raises(OSError):  # the servers are gone with it
        urllib.request.urlopen(page, timeout=5)


def test_resume_with_nothing_to_do_brings_the_view_up_to_date(tmp_path):
    mcap, rrd = tmp_path / "r.mcap", tmp_path / "r.rrd"
    shutil.copy(SAMPLE, mcap)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[: SAMPLE.stat().st_size // 2])
    to_rerun(cut, rrd)  # the view of a resume killed while rebuilding it: behind its record
    assert "the record now holds 30" in stale_reason(rrd, mcap)
    done = subprocess.run([*GAPS, "resume", str(mcap)], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "nothing to do" in done.stdout.lower() + done.stderr.lower(), done.stderr
    assert stale_reason(rrd, mcap) == "" and "rebuilt from the record" in done.stdout
    again = subprocess.run([*GAPS, "resume", str(mcap)], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert "rebuilt" not in again.stdout  # current: left as it is


def test_a_fresh_view_is_served_as_it_is(tmp_path):
    out = tmp_path / "t"
    done = subprocess.run([*GAPS, "train", "--iterations", "20", "--quiet", "--out", str(out)], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert stale_reason(Path(f"{out}.rrd"), Path(f"{out}.mcap")) == ""


def test_a_sweep_streams_every_run_as_its_own_recording(tmp_path, sink):
    from replay.sweep import RecordOptions, plan, sweep

    specs = plan(["lqr1d", "lqr2d"], ["gaps"], [0, 1], {"iterations": 30}, tmp_path / "runs")
    result = sweep(specs, tmp_path / "runs", workers=2, options=RecordOptions(live=sink.url), quiet=True)
    assert [r.status for r in result.runs] == ["done"] * 4
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            recordings = rc.RrdReader(sink.saved).recordings() if sink.saved.exists() else []
        if len(recordings) == 4:
            break
        time.sleep(0.5)
    assert sorted(r.application_id for r in recordings) == ["gaps lqr1d gaps"] * 2 + ["gaps lqr2d gaps"] * 2
    names = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = rc.RrdReader(sink.saved)
        for entry in recordings:
            for chunk in reader.stream(store=entry):
                if chunk.entity_path == "/__properties":
                    names += [r.get("RecordingInfo:name") for r in chunk.to_record_batch().to_pylist()]
    assert sorted(n[0] for n in names if n) == ["lqr1d/gaps/seed0", "lqr1d/gaps/seed1", "lqr2d/gaps/seed0",
                                                "lqr2d/gaps/seed1"]
    for spec in specs:  # and every run's files are as without a viewer
        assert stale_reason(spec.path.with_suffix(".rrd"), spec.path) == ""
    assert "live" not in (tmp_path / "runs" / "sweep.json").read_text()
