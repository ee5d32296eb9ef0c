"""Review of issues 20 and 21 (live views, working with runs): what an outside tester found, one
test per finding (each failed before its fix)."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("CI", "1")

import pytest
from conftest import record_run

from gaps import Config
from gaps.events import IterationDone, RunStarted
from recorders.mcap_reader import RecordFollower, RecordingError

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
GAPS = [sys.executable, "-m", "replay.cli"]
ENV = {**os.environ, "CI": "1", "PYTHONPATH": str(REPO)}


def gaps(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*GAPS, *args], capture_output=True, text=True, timeout=300, cwd=cwd, env=ENV)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Path, Path]:
    """Two finished lqr1d records of different runs: seed 1 with 5 iterations, seed 2 with 8."""
    root = tmp_path_factory.mktemp("two")
    a, b = root / "a.mcap", root / "b.mcap"
    record_run(Config(env="lqr1d", algo="gaps", iterations=5, seed=1, batch=20, eval_episodes=50), a)
    record_run(Config(env="lqr1d", algo="gaps", iterations=8, seed=2, batch=20, eval_episodes=50), b)
    return a, b


# -- gaps view --follow: a record replaced by another run is not its continuation ------------------

def test_the_follower_reads_a_record_replaced_by_another_run_from_its_start(two_runs, tmp_path):
    """Following a.mcap (seed 1, 5 iterations) and then `gaps train --force` writing another run
    (seed 2, 8 iterations) there: the follower spliced the new run's iterations 5-7 onto the old
    run's 0-4, as if it were a resume of it (and follow() said "a continued record (a resume)")."""
    a, b = two_runs
    path = tmp_path / "f.mcap"
    shutil.copy(a, path)
    follower = RecordFollower(path)
    first = follower.poll()
    assert [e.iteration for e in first if isinstance(e, IterationDone)] == list(range(5))
    new = tmp_path / ".f.new"
    shutil.copy(b, new)
    os.replace(new, path)  # as OutputFile.publish() of gaps train --force
    seen = follower.poll()
    assert follower.records == 2
    assert isinstance(seen[0], RunStarted) and seen[0].config.seed == 2
    assert [e.iteration for e in seen if isinstance(e, IterationDone)] == list(range(8))
    # a continued record (a resume: the same identity) is still read on, nothing twice
    follower = RecordFollower(path)
    assert len([e for e in follower.poll() if isinstance(e, IterationDone)]) == 8
    shutil.copy(b, new)
    os.replace(new, path)
    again = follower.poll()
    assert follower.records == 1 and follower.replaced == 1
    assert not [e for e in again if isinstance(e, (IterationDone, RunStarted))]


class _FakeViewer:
    url = "rerun+http://127.0.0.1:9/proxy"  # (nothing listens: the stream goes nowhere, which changes nothing)
    web = False

    def running(self) -> bool:
        return True


def test_follow_says_the_record_was_replaced_by_another_run_and_starts_a_new_recording(two_runs, tmp_path,
                                                                                          monkeypatch):
    from recorders import rerun_live

    a, b = two_runs
    path = tmp_path / "f.mcap"
    shutil.copy(a, path)
    opened = []

    class Writer:  # what follow() makes of the events, without a viewer
        def __init__(self, path, *, metadata, live, recording_id=None) -> None:
            self.iterations, self.recording_id = [], recording_id
            opened.append(self)

        def frame(self, kind, f) -> None:
            if kind == "iteration":
                self.iterations.append(f["iteration"])

        def close(self) -> None:
            pass

    monkeypatch.setattr(rerun_live, "RrdWriter", Writer)
    replaced = {"done": False}
    real_poll = RecordFollower.poll

    def poll(self):
        events = real_poll(self)
        if self.finished and not replaced["done"]:
            replaced["done"] = True
            new = tmp_path / ".f.new"
            shutil.copy(b, new)
            os.replace(new, path)
        return events

    monkeypatch.setattr(RecordFollower, "poll", poll)
    log = io.StringIO()
    rerun_live.follow(path, _FakeViewer(), stream=log, poll_seconds=0.01, stop_after=3)
    text = log.getvalue()
    assert "replaced by another record" in text and "a continued record" not in text, text
    assert len(opened) == 2 and opened[0].recording_id != opened[1].recording_id
    assert sorted(set(opened[1].iterations)) == list(range(8)), opened[1].iterations


# -- --live-web: a SIGTERM ends the process, servers and all ---------------------------------------

def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to see the servers")
@pytest.mark.parametrize("command", ["train", "sweep"])
def test_sigterm_stops_a_live_web_run_and_its_servers(tmp_path, command):
    """SIGTERM (a scheduler, `timeout`, kill) to `gaps train --live-web` stopped the training but the
    process stayed, serving "until Ctrl-C", with its rerun server: it needed a second signal."""
    from conftest import wait_for_iterations

    if command == "train":
        args, record = ["train", "--env", "lqr1d", "--iterations", "1000000", "--out", str(tmp_path / "x")], \
            tmp_path / "x.mcap"
    else:
        args, record = ["sweep", "--env", "lqr1d", "--algo", "gaps", "--seeds", "0-0", "--iterations", "1000000",
                        "--workers", "1", "--out", str(tmp_path / "s")], tmp_path / "s" / "lqr1d-gaps-seed0.mcap"
    # (--record-batches none: a million full iterations are ~26 GB, which the sweep refuses on a fuller disk)
    proc = subprocess.Popen([*GAPS, *args, "--quiet", "--no-rerun", "--live-web", "--record-batches", "none"], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_iterations(record, 5, timeout=120)
        servers = [p for p in _children(proc.pid) if "rerun" in (Path("/proc") / str(p) / "cmdline").read_bytes()
                   .decode(errors="replace")]
        assert servers, "no rerun server started"
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=45)  # (it used to wait for a Ctrl-C)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == (128 + signal.SIGTERM if command == "train" else 130)
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in servers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in servers)


# -- gaps replay info: damage in the last iterations is named, not a failure -----------------------

def test_info_names_damage_in_the_last_iterations_chunks_and_shows_the_rest(two_runs, tmp_path):
    """A bit flipped in one of the last 10 iterations' chunks of a finished record: `replay info` said
    only "error: ... damaged: CRC check failed" (exit 2) since it reads the batch J (last 10) from
    those chunks; before, and as its --help says, it showed the run and "file: DAMAGED" (exit 1)."""
    from mcap.reader import make_reader

    _, b = two_runs
    with open(b, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(b.read_bytes())
    data[chunks[3].chunk_start_offset + 200] ^= 1 << 6  # iteration 2: one of the last 10
    path = tmp_path / "d.mcap"
    path.write_bytes(bytes(data))
    info = gaps("replay", "info", str(path))
    assert info.returncode == 1, info.stderr
    assert "file: DAMAGED: CRC check failed in the chunk at offset" in info.stdout
    assert "gaps on lqr1d, seed 2" in info.stdout and "batch J (last 8): n/a" in info.stdout
    as_json = gaps("replay", "info", str(path), "--json")
    d = json.loads(as_json.stdout)
    assert as_json.returncode == 1 and d["batch_J_last10"] is None and "CRC check failed" in d["damage"]


def test_the_follower_says_when_the_file_is_truncated_under_it(tmp_path):
    """A record truncated in place while followed (not a gaps writer: `> RUN.mcap`, a tool that
    rewrites it): the follower waited silently forever, and follow() later said "its writer ended"."""
    data = SAMPLE.read_bytes()
    path = tmp_path / "t.mcap"
    path.write_bytes(data[:len(data) // 2])
    follower = RecordFollower(path)
    assert any(isinstance(e, IterationDone) for e in follower.poll())
    with open(path, "r+b") as f:
        f.truncate(1000)
    with pytest.raises(RecordingError, match="truncated to 1000 bytes"):
        follower.poll()


# -- replay.scalars ---------------------------------------------------------------------------------

def test_scalars_of_an_empty_list_says_that_nothing_was_given():
    """`replay.scalars([])` (e.g. a glob that matched nothing) raised "no record (*.mcap) in " -- a
    sentence that ends where the inputs should be."""
    import replay
    from replay.many import NoRecords

    with pytest.raises(NoRecords, match="no records given"):
        replay.scalars([])


# -- gaps report: the default folder of chosen records ---------------------------------------------

def test_the_default_report_folder_is_never_a_link_followed_nor_called_out(two_runs, tmp_path):
    """`gaps report a.mcap` writes into report-a/ beside it. A symbolic link there (to a folder
    the user has) was followed and the report written into its target, never asked for; a file
    there was refused as "--out report-a is not a folder" when no --out was given."""
    a, _ = two_runs
    shutil.copy(a, tmp_path / "a.mcap")
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (tmp_path / "report-a").symlink_to(theirs)
    linked = gaps("report", "a.mcap", cwd=tmp_path)
    assert linked.returncode == 2 and "symbolic link" in linked.stderr and "--out DIR" in linked.stderr, linked.stderr
    assert list(theirs.iterdir()) == []  # nothing written through the link
    (tmp_path / "report-a").unlink()
    (tmp_path / "report-a").write_text("mine")
    filed = gaps("report", "a.mcap", cwd=tmp_path)
    assert filed.returncode == 2 and "--out report-a" not in filed.stderr and "default folder" in filed.stderr
    assert (tmp_path / "report-a").read_text() == "mine"
    chosen = gaps("report", "a.mcap", "--out", "theirs", cwd=tmp_path)  # asked for: written there
    assert chosen.returncode == 0 and (theirs / "report.md").is_file(), chosen.stderr


# -- gaps reproduce with train flags: the report says it is not Table 1 ----------------------------

def test_a_smoke_reproduce_report_says_its_rows_are_not_table_1s_settings(tmp_path):
    """`gaps reproduce table1 --iterations 2 --eval-episodes 100` (the quick smoke run issue 21 asked
    for) wrote a report.md with the paper's J beside each 2-iteration row and nothing in it saying
    the settings were not the paper's (only a line on stderr, gone with the terminal)."""
    done = gaps("reproduce", "table1", "--envs", "lqr1d", "--seeds", "0-0", "--iterations", "2", "--eval-episodes",
                "100", "--no-rerun", "--quiet", "--out", str(tmp_path / "t1"))
    assert done.returncode == 0, done.stderr
    text = (tmp_path / "t1" / "report.md").read_text()
    assert "paper J" in text
    assert "Not Table 1's settings" in text and "lqr1d gaps: eval_episodes=100 (preset 10000), iterations=2 (preset " \
        in text, text
    rows = json.loads((tmp_path / "t1" / "report.json").read_text())["rows"]
    assert all("iterations=2" in row["not_table1_settings"] for row in rows)


def test_runs_with_the_presets_are_table_1s_settings():
    import dataclasses

    from replay.report import preset_differences

    class Run:  # (what preset_differences reads of a RunRecord)
        def __init__(self, **settings) -> None:
            self.config = dataclasses.asdict(Config(**settings).resolved())

    assert preset_differences([Run(env="lqr1d", algo="gaps", seed=3), Run(env="lqr1d", algo="gaps", seed=4,
                                                                              threads=2)]) == ""
    assert preset_differences([Run(env="lqr2d", algo="gpomdp", seed=0, sigma=0.5)]).startswith("sigma=0.5 (preset ")


# -- a stop signal while a viewer process is being started ----------------------------------------

_SIGNAL_WHILE_FORKING = r"""
import os, signal, subprocess, sys
from recorders.rerun_view import start_process

armed = True
def deliver():  # the signal comes while Popen forks (its Python hooks run: a preexec_fn is given)
    if armed:
        os.kill(os.getpid(), signal.SIGTERM)
os.register_at_fork(after_in_parent=deliver)

def stop(signum, frame):  # as gaps view's SIGTERM handler (_StopOnSignal)
    raise KeyboardInterrupt
signal.signal(signal.SIGTERM, stop)
start = subprocess.Popen if sys.argv[1] == "popen" else start_process
try:
    child = start(["sleep", "30"], preexec_fn=lambda: None)
    armed = False
    print("not interrupted", child.poll())
    child.kill()
except KeyboardInterrupt:
    print("interrupted")
"""


@pytest.mark.skipif(not hasattr(os, "register_at_fork"), reason="needs os.register_at_fork")
def test_a_signal_while_the_viewer_process_forks_is_not_lost(tmp_path):
    """`gaps view RUN.mcap --web`, SIGTERM right after "serving ..." (tests/test_analysis.py's
    test_view_stopped_by_sigterm_leaves_no_scratch_folder failed 9 of 10 times on a loaded machine):
    the signal came while Popen forked the web viewer, its handler's KeyboardInterrupt was raised in
    the fork's hook and dropped ("Exception ignored in _releaseLock"), and gaps view then waited for
    a viewer that never exits. Here the signal is sent from that hook, deterministically."""
    def run(how: str) -> str:
        return subprocess.run([sys.executable, "-c", _SIGNAL_WHILE_FORKING, how], capture_output=True, text=True,
                              timeout=60, cwd=REPO, env=ENV).stdout.strip()

    assert run("popen") == "not interrupted None"  # the mechanism: plain Popen loses the signal
    assert run("start_process") == "interrupted"


# -- one name per J: the train summary and the view's log ------------------------------------------

def test_train_and_the_view_name_each_J_as_info_and_report_do(tmp_path):
    """Issue 21 gave each quantity one name ("batch J (last 10)", "evaluated J (N episodes, 95%
    CI)") in info and the report; gaps train's summary still said "J, batch mean of the last 10
    iterations" and "J of the final policy, N fresh episodes", and the Rerun view's log said
    "final J" for the last batch's J (which sweep.json's final_J is not: the evaluation)."""
    import rerun.chunk as rc

    done = gaps("train", "--env", "lqr1d", "--iterations", "4", "--batch", "20", "--eval-episodes", "50",
                "--out", str(tmp_path / "r"))
    assert done.returncode == 0, done.stderr
    assert "batch J (last 4): " in done.stdout and "evaluated J (50 episodes, 95% CI): " in done.stdout, done.stdout
    assert "batch mean of the last" not in done.stdout and "fresh episodes:" not in done.stdout
    texts = [str(row) for chunk in rc.RrdReader(tmp_path / "r.rrd").stream() if chunk.entity_path == "/log"
             for row in chunk.to_record_batch().to_pylist()]
    finished = [t for t in texts if "run finished" in t]
    assert finished and "batch J (last iteration)" in finished[0] and "final J" not in finished[0], finished


def test_follow_of_a_file_that_is_no_record_ends_at_once(tmp_path):
    """`gaps view notes.txt --follow --web`: "error: ... not an MCAP file; the view keeps what it had
    (Ctrl-C stops)" -- and it kept serving an empty viewer until Ctrl-C."""
    from recorders import rerun_live

    path = tmp_path / "notes.mcap"
    path.write_text("not a record, just text\n")
    log = io.StringIO()
    t0 = time.monotonic()
    code = rerun_live.follow(path, _FakeViewer(), stream=log, poll_seconds=0.01, stop_after=20)
    assert code == 2 and time.monotonic() - t0 < 10, log.getvalue()
    assert "not an MCAP file" in log.getvalue() and "keeps what it had" not in log.getvalue()


# -- gaps --version (and every record's git_commit): the checkout the package runs from --------------

def test_a_package_installed_inside_another_repository_names_no_commit(tmp_path, monkeypatch):
    """`pip install gaps-toolkit` into a venv inside one's own project repository: `gaps --version`
    (and every record's git_commit) named that project's commit, found by git above site-packages."""
    import gaps
    from recorders.mcap_recorder import git_state

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    project = tmp_path / "project"
    site = project / ".venv" / "lib" / "site-packages"
    (site / "gaps").mkdir(parents=True)
    (site / "gaps" / "__init__.py").write_text("")
    for command in (["init", "-q"], ["-c", "user.email=t@t", "-c", "user.name=t", "commit", "-q", "--allow-empty",
                                     "-m", "theirs"]):
        subprocess.run(["git", "-C", str(project), *command], check=True, capture_output=True)
    monkeypatch.setattr(gaps, "__file__", str(site / "gaps" / "__init__.py"))
    assert git_state()["git_commit"] == ""
    monkeypatch.undo()
    here = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert git_state()["git_commit"] == here  # the checkout itself still names its commit


def test_scalars_takes_a_setting_that_is_a_column_already_or_named_twice(two_runs):
    """`replay.scalars(paths, config=["seed"])` (or "env", "algo", or a setting named twice) raised
    pandas' "ValueError: cannot insert seed, already exists"."""
    import replay

    a, b = two_runs
    table = replay.scalars([a, b], config=["seed", "sigma", "env", "sigma", "iterations"])
    assert list(table.columns[:7]) == ["run", "env", "algo", "seed", "settings", "sigma", "iterations"]
    assert sorted(set(table.seed)) == [1, 2] and sorted(set(table.iterations)) == [5, 8]


# -- an empty file name (an unset shell variable) --------------------------------------------------

def test_an_empty_out_is_refused_not_taken_as_here(two_runs, tmp_path):
    """`gaps report runs/ --out "$DIR"` with DIR unset wrote report.md, report.csv, report.json and
    figures/ into the current folder, replacing a report.md there (gaps train and sweep refuse
    --out ''); `gaps replay export RUN --csv ''` ended in a traceback."""
    a, _ = two_runs
    (tmp_path / "report.md").write_text("my own notes")
    done = gaps("report", str(a), "--out", "", cwd=tmp_path)
    assert done.returncode == 2 and "--out ''" in done.stderr and "Traceback" not in done.stderr
    assert (tmp_path / "report.md").read_text() == "my own notes" and not (tmp_path / "figures").exists()
    for flag in ("--csv", "--parquet"):
        export = gaps("replay", "export", str(a), flag, "", cwd=tmp_path)
        assert export.returncode == 2 and "Traceback" not in export.stderr, export.stderr
        assert export.stderr.count("\n") == 1 and f"{flag} ''" in export.stderr
