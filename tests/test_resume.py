"""Exact resume: a record cut anywhere continues to the record of the run never interrupted.

Identity is checked message by message: every topic but /run/wall_clock, serialized bytes and
log/publish times (`record_messages`). Cuts are made by truncating a complete record at chosen
byte offsets (what a kill -9 or a full disk leaves, and harsher: offsets inside chunks), by
kill -9 of real training processes, and by Ctrl-C.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import assert_identical, record_config

from gaps import Config, TrainingDiverged, train
from gaps.events import IterationDone, RunEvaluated, RunFinished
from recorders.mcap_reader import RecordingError, read_recording
from recorders.mcap_recorder import McapRecorder
from replay.resume import NothingToResume, ResumeError, prepare_resume, resume
from replay.run import open_run

REPO = Path(__file__).resolve().parent.parent

CONFIGS = {
    "gpomdp-lqr1d": dict(env="lqr1d", algo="gpomdp", iterations=80),
    "gaps-lqr1d-constant": dict(env="lqr1d", algo="gaps", iterations=220),  # splits at 10, 20, 156, 184
    "gaps-lqr1d-adam-retries": dict(env="lqr1d", algo="gaps", iterations=200, optimizer="adam", step_size=0.01,
                                    expansion_retries=1000, max_splits=6),
    "gaps-lqr2d": dict(env="lqr2d", algo="gaps", iterations=120, optimizer="adam", step_size=0.01,
                       expansion_retries=5),
    "gpomdp-lqr2d": dict(env="lqr2d", algo="gpomdp", iterations=60),
    "gaps-minigolf": dict(env="minigolf", algo="gaps", iterations=50, batch=40, max_epoch_iterations=12,
                          expansion_retries=3, eval_episodes=200),
    "gpomdp-minigolf": dict(env="minigolf", algo="gpomdp", iterations=30, batch=40, eval_episodes=200),
}
SWIMMER = dict(env="swimmer", algo="gaps", iterations=8, batch=8, horizon=30, max_epoch_iterations=3,
               expansion_retries=3, eval_episodes=8, threads=1)


record = record_config


def chunk_ends(path: Path) -> dict[int, int]:
    """Iteration k -> byte offset just after its chunk (and message indexes): a cut there keeps
    iterations 0..k exactly. Key -1: the run's start; key "first": where the first chunk begins."""
    with open(path, "rb") as f:
        indexes = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    ends = {"first": indexes[0].chunk_start_offset}
    for ci, following in zip(indexes, indexes[1:]):
        ends[ci.message_start_time // 1_000_000_000 - 1] = following.chunk_start_offset
    return ends


def cut_copy(full: Path, at: int, dest: Path) -> Path:
    dest.write_bytes(full.read_bytes()[:at])
    return dest


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    folder = tmp_path_factory.mktemp("resume-ref")
    return {name: record(c, folder / f"{name}.mcap") for name, c in CONFIGS.items()}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_cut_anywhere_then_resume_is_identical(name, references, tmp_path):
    full = references[name]
    size = full.stat().st_size
    ends = chunk_ends(full)
    with open_run(full) as run:
        splits = run.expansions
    first_chunk_end = ends[-1]  # the run's start: RunStarted and the first partition
    rng = np.random.default_rng(np.random.SeedSequence(abs(hash(name)) % 2**32))
    offsets = sorted(set(rng.integers(first_chunk_end, size, 10).tolist()))
    for s in splits[:2]:  # exactly after a split's iteration, and after the one before it
        offsets += [ends[s], ends[s - 1]]
    assert len(offsets) >= 10
    for i, at in enumerate(offsets):
        cut = cut_copy(full, at, tmp_path / f"cut{i}.mcap")
        resume(cut)
        assert_identical(cut, full)


def test_cut_before_the_run_started_is_refused(references, tmp_path):
    full = references["gpomdp-lqr1d"]
    for at in (0, 5, 40, chunk_ends(full)["first"] + 20):
        cut = cut_copy(full, at, tmp_path / "early.mcap")
        before = cut.read_bytes()
        with pytest.raises((ResumeError, RecordingError)) as info:
            resume(cut)
        assert "\n" not in str(info.value)
        assert cut.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))  # nothing changed


def test_swimmer_cut_and_resume(tmp_path):
    full = record(SWIMMER, tmp_path / "swimmer.mcap")
    ends = chunk_ends(full)
    for k in (2, 5):
        cut = cut_copy(full, ends[k] + 17, tmp_path / f"s{k}.mcap")  # inside the next chunk
        resume(cut)
        assert_identical(cut, full)


@pytest.mark.parametrize("mode", ["searches", "none"])
def test_records_without_every_batch_resume_exactly(mode, tmp_path):
    config = CONFIGS["gaps-lqr1d-constant"]
    full = record(config, tmp_path / "full.mcap", record_batches=mode)
    with open_run(full) as run:
        with_batch = [k for k in range(run.n_iterations) if run.iteration(k).batch is not None]
        assert with_batch == (sorted({s.iteration for s in run.searches}) if mode == "searches" else [])
    ends = chunk_ends(full)
    for k in (100, 156):  # 156: a split; its batch is the tail's, when recorded
        cut = cut_copy(full, ends[k], tmp_path / f"c{k}.mcap")
        resume(cut)
        assert_identical(cut, full)


POOLED = dict(env="lqr1d", algo="gaps", iterations=90, optimizer="adam", step_size=0.01, split_test="inner-product",
              split_window=10, max_splits=5, expansion_retries=20, max_epoch_iterations=14, seed=4, eval_episodes=50)


@pytest.mark.parametrize("mode", ["all", "searches", "none"])
def test_pooled_searches_resume_exactly(mode, tmp_path):
    """--split-window 10: a cut anywhere in a convergence window (the batches the next pooled search
    will use are drawn again from their seed streams), right before and right after an attempt, and
    inside an attempt's chunk; with every --record-batches mode (searches: the continued record
    keeps the window's batches on /split/batch as the uninterrupted one did)."""
    full = record(POOLED, tmp_path / "full.mcap", record_batches=mode)
    with open_run(full) as run:
        attempts = sorted({s.iteration for s in run.searches})
    assert len(attempts) >= 3
    ends = chunk_ends(full)
    cuts = [ends[attempts[0] - 1], ends[attempts[0] - 5], ends[attempts[1]], ends[attempts[1] - 1] + 40,
            ends[attempts[2] - 2]]
    for i, at in enumerate(cuts):
        cut = cut_copy(full, at, tmp_path / f"cut{i}.mcap")
        resume(cut)
        assert_identical(cut, full)


def test_extend_a_finished_run_equals_a_longer_run(references, tmp_path):
    short = record(CONFIGS["gaps-lqr1d-constant"] | {"iterations": 100}, tmp_path / "short.mcap")
    with pytest.raises(NothingToResume):
        prepare_resume(short)
    resume(short, iterations=220)
    assert_identical(short, references["gaps-lqr1d-constant"])
    with open(short, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    (entry,) = json.loads(meta["gaps.run"]["resumed_from"])
    assert entry["resumed_at_iteration"] == 100 and entry["source_digest"].startswith("sha256:")
    assert json.loads(meta["gaps.run"]["config_json"])["iterations"] == 220


def test_resume_twice_and_out_leaves_the_original(references, tmp_path):
    full = references["gaps-lqr1d-adam-retries"]
    ends = chunk_ends(full)
    cut = cut_copy(full, ends[40], tmp_path / "twice.mcap")
    original = cut.read_bytes()
    resume(cut, iterations=90, out=tmp_path / "other.mcap")  # --out: the original stays as it was
    assert cut.read_bytes() == original
    resume(cut, iterations=90)
    resume(cut, iterations=200)  # and again, from the 90 iterations of the first resume
    assert_identical(cut, full)
    with open(cut, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert [e["resumed_at_iteration"] for e in json.loads(meta["gaps.run"]["resumed_from"])] == [41, 90]


def test_a_resumed_record_cut_inside_its_copied_prefix_resumes_again(references, tmp_path):
    """A resumed record starts like a live one (its metadata before the first chunk), so a cut
    anywhere in it, also before the iteration it was resumed at, still resumes."""
    full = references["gaps-lqr1d-constant"]
    ends = chunk_ends(full)
    path = cut_copy(full, ends[150], tmp_path / "again.mcap")
    resume(path)
    assert_identical(path, full)
    cut_copy(path, chunk_ends(path)[60], path)
    resume(path)
    assert_identical(path, full)
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert [e["resumed_at_iteration"] for e in json.loads(meta["gaps.run"]["resumed_from"])] == [61]


def test_failure_during_resume_leaves_the_original_intact(references, tmp_path, monkeypatch):
    full = references["gaps-lqr1d-constant"]
    cut = cut_copy(full, chunk_ends(full)[150], tmp_path / "fail.mcap")
    original = cut.read_bytes()
    calls = {"n": 0}
    real = McapRecorder.copy_message

    def failing(self, *args):
        calls["n"] += 1
        if calls["n"] == 300:
            raise OSError(28, "No space left on device")
        return real(self, *args)

    monkeypatch.setattr(McapRecorder, "copy_message", failing)
    with pytest.raises(OSError):
        resume(cut)
    assert cut.read_bytes() == original and not list(tmp_path.glob(".*.tmp"))
    monkeypatch.setattr(McapRecorder, "copy_message", real)
    resume(cut)
    assert_identical(cut, full)


SIGNAL_DURING_COPY = """
import os, signal, sys
from recorders.mcap_recorder import McapRecorder
from replay.cli import main
real, calls = McapRecorder.copy_message, [0]
def copy_message(self, *args):
    calls[0] += 1
    if calls[0] == 300:
        os.kill(os.getpid(), getattr(signal, sys.argv[2]))
    return real(self, *args)
McapRecorder.copy_message = copy_message
sys.exit(main(["resume", sys.argv[1], "--no-rerun", "--quiet"]))
"""


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_while_the_record_is_copied_leaves_the_original_and_no_temporary_file(sig, references, tmp_path):
    full = references["gaps-lqr1d-constant"]
    cut = cut_copy(full, chunk_ends(full)[150], tmp_path / "sig.mcap")
    original = cut.read_bytes()
    done = subprocess.run([sys.executable, "-c", SIGNAL_DURING_COPY, str(cut), sig], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert done.returncode == 128 + getattr(signal, sig), done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert cut.read_bytes() == original and not list(tmp_path.glob(".*.tmp"))


def test_a_full_disk_while_the_record_is_copied_is_exit_74_and_changes_nothing(references, tmp_path):
    full = references["gaps-lqr1d-constant"]
    cut = cut_copy(full, chunk_ends(full)[150], tmp_path / "full-disk.mcap")
    original = cut.read_bytes()
    limit = len(original) // 2  # the copy cannot be completed: EFBIG, as a full disk gives ENOSPC
    done = subprocess.run([sys.executable, "-m", "replay.cli", "resume", str(cut), "--no-rerun", "--quiet"],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    assert done.returncode == 74, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "unchanged" in done.stderr, done.stderr
    assert cut.read_bytes() == original and not list(tmp_path.glob(".*.tmp"))


def test_refusals(references, tmp_path):
    full = references["gaps-lqr1d-constant"]
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_bytes(b"hello")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        prepare_resume(not_mcap)
    with pytest.raises(ResumeError, match="no such record"):
        prepare_resume(tmp_path / "missing.mcap")
    # A tail that does not re-check: the last complete iteration's update is altered.
    events = [e for e in read_recording(full).events if not isinstance(e, (RunEvaluated, RunFinished))]
    tampered = tmp_path / "tampered.mcap"
    writer = McapRecorder(tampered, command_line=["test"])
    for e in events:
        if isinstance(e, IterationDone) and e.iteration > 30:
            break
        if isinstance(e, IterationDone) and e.iteration == 30:
            e = dataclasses.replace(e, params_after=e.params_after + 1e-9)
        writer.record(e)
    writer.close()
    before = tampered.read_bytes()
    with pytest.raises(ResumeError, match="does not re-check"):
        prepare_resume(tampered)
    assert tampered.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))
    # A record that another process is writing.
    locked = cut_copy(full, chunk_ends(full)[20], tmp_path / "locked.mcap")
    with open(locked, "rb") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ResumeError, match="locked"):
            prepare_resume(locked)
        # With --out, the message names the file that is locked (the original), not the new one.
        with pytest.raises(ResumeError, match=f"^{locked} is being written by another process"):
            prepare_resume(locked, out=tmp_path / "new.mcap")
        assert not (tmp_path / "new.mcap").exists()
    # --out onto a folder: said so (it said "use --force", which cannot replace a folder).
    (tmp_path / "folder").mkdir()
    with pytest.raises(ResumeError, match="is a directory; give a file name"):
        prepare_resume(cut_copy(full, chunk_ends(full)[20], tmp_path / "cut.mcap"), out=tmp_path / "folder")
    # A diverged run is not continued.
    diverged = tmp_path / "diverged.mcap"
    rec = McapRecorder(diverged, command_line=["test"])
    with pytest.raises(TrainingDiverged), np.errstate(all="ignore"):
        train(Config(env="lqr1d", algo="gpomdp", iterations=200, step_size=1e6, optimizer="constant"), rec)
    rec.close()
    with pytest.raises(ResumeError, match="diverged"):
        prepare_resume(diverged)


# -- real processes: kill -9, Ctrl-C, a kill during the resume itself --------------------------

def _flags(config: dict) -> list[str]:
    return [x for k, v in config.items() for x in (f"--{k.replace('_', '-')}", str(v))]


def _cli(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "replay.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def _iterations_in(path: Path) -> int:
    try:
        return len(read_recording(path).iterations)
    except RecordingError:
        return -1


def _kill_at(args: list[str], path: Path, when: float, sig=signal.SIGKILL) -> subprocess.CompletedProcess | None:
    """Start `gaps ARGS`, wait until `path` exists and `when` more seconds pass, send `sig`."""
    proc = _cli(*args)
    deadline = time.monotonic() + 60
    while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(when)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


LONG = {  # long enough that a kill lands in the middle of training
    "gaps-lqr1d": dict(env="lqr1d", algo="gaps", iterations=1500, optimizer="adam", step_size=0.01,
                       expansion_retries=1000, max_splits=10),
    "gpomdp-lqr2d": dict(env="lqr2d", algo="gpomdp", iterations=1500),
    "gaps-lqr2d-constant": dict(env="lqr2d", algo="gaps", iterations=1200, expansion_retries=20),
    "gaps-minigolf": dict(env="minigolf", algo="gaps", iterations=150, batch=50, max_epoch_iterations=12,
                          expansion_retries=5, eval_episodes=200),
    "gpomdp-minigolf": dict(env="minigolf", algo="gpomdp", iterations=150, batch=50, eval_episodes=200),
    "gaps-swimmer": SWIMMER | {"iterations": 30},
}


def _kill_and_resume_trials(name: str, moments: list[float], tmp_path: Path) -> list[int]:
    config = LONG[name]
    reference = record(config, tmp_path / f"{name}-ref.mcap")
    kept = []
    for i, when in enumerate(moments):
        path = tmp_path / f"{name}-{i}.mcap"
        _kill_at(["train", *_flags(config), "--out", str(path), "--no-rerun", "--quiet"], path, when)
        kept.append(_iterations_in(path))
        result = subprocess.run([sys.executable, "-m", "replay.cli", "resume", str(path), "--no-rerun", "--quiet"],
                                capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        if kept[-1] < 0:  # killed before the run's start was written: resume refuses, one line
            assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
            continue
        assert result.returncode == 0, result.stderr
        assert_identical(path, reference)
    return kept


def test_kill_9_then_gaps_resume(tmp_path):
    kept = _kill_and_resume_trials("gaps-lqr1d", [0.6], tmp_path)
    assert kept[0] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", list(LONG))
def test_kill_9_at_ten_random_moments(name, tmp_path):
    reference_time = time.monotonic()
    record(LONG[name], tmp_path / "timing.mcap")
    duration = time.monotonic() - reference_time
    rng = np.random.default_rng(np.random.SeedSequence(len(name)))
    kept = _kill_and_resume_trials(name, list(rng.uniform(0.0, 1.2 * duration, 10)), tmp_path)
    print(f"{name}: complete iterations kept by the 10 kills (-1: before the run's start): {kept}")
    assert sum(k > 0 for k in kept) >= 5, kept  # most kills land mid-run


def test_ctrl_c_then_resume(tmp_path):
    config = LONG["gaps-lqr1d"]
    path = tmp_path / "int.mcap"
    done = _kill_at(["train", *_flags(config), "--out", str(path), "--no-rerun", "--quiet"], path, 0.5, signal.SIGINT)
    assert done.returncode == 130 and "interrupted after" in done.stderr
    with open_run(path) as run:
        assert run.complete and run.finished.reason == "interrupted" and 0 < run.n_iterations < 1500
    result = subprocess.run([sys.executable, "-m", "replay.cli", "resume", str(path)], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr
    assert "continuing gaps on lqr1d" in result.stderr and path.with_suffix(".rrd").exists()
    assert_identical(path, record(config, tmp_path / "ref.mcap"))


def test_kill_during_the_resume_then_resume_again(tmp_path):
    config = LONG["gaps-lqr1d"] | {"iterations": 2500}
    path = tmp_path / "cut.mcap"
    _kill_at(["train", *_flags(config), "--out", str(path), "--no-rerun", "--quiet"], path, 0.4)
    before = path.read_bytes()
    n_before = _iterations_in(path)
    assert n_before > 0
    for when in (0.0, 0.05, 0.3, 1.0):
        _kill_at(["resume", str(path), "--no-rerun", "--quiet"], path, when)
        now = _iterations_in(path)
        # Either the original, untouched, or a longer record with the same prefix.
        assert path.read_bytes() == before or now >= n_before, (when, now, n_before)
    subprocess.run([sys.executable, "-m", "replay.cli", "resume", str(path), "--no-rerun", "--quiet"], check=True,
                   capture_output=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert_identical(path, record(config, tmp_path / "ref.mcap"))
