"""Issue 19, the second outside reliability audit: one test (or a few) per item, each of which
failed before its fix.

Full disks are made by a small tmpfs in a private mount namespace (`unshare -rm`) where this
process may mount one, and otherwise by a fake ENOSPC at the write layer (`os.write` raising
OSError(ENOSPC) once a budget of bytes is spent); the tests say which they used. Ray is started
only on 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0) and shut down here.
"""

from __future__ import annotations

import csv
import json
import os
import random
import re
import resource
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_identical
from mcap.reader import make_reader

from gaps import Config, train
import recorders.mcap_reader as mcap_reader
from recorders.mcap_reader import RecordingError, read_recording
from recorders.mcap_recorder import McapRecorder
from recorders.output import OutputFile
from replay.report import report
from replay.run import open_run
from replay.resume import ResumeError, resume
from test_hardening import can_mount_tmpfs

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO), "CI": "1", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
GAPS = [sys.executable, "-m", "replay.cli"]


def gaps(*args, timeout=300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*GAPS, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=ENV, **kw)


def one_line_error(done: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in done.stderr, done.stderr
    lines = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(lines) == 1, done.stderr
    return lines[0]


def record(path: Path, **settings) -> Path:
    rec = McapRecorder(path, command_line=["test"])
    try:
        train(Config(**{"env": "lqr1d", "algo": "gaps", "seed": 0, **settings}), rec)
    finally:
        rec.close()
    return path


def chunks(path: Path) -> list:
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Path:
    """A finished 40-iteration lqr1d GAPS record (splits at 10 and 20)."""
    return record(tmp_path_factory.mktemp("full") / "full.mcap", iterations=40)


# -- 1. a damaged record is refused, not resumed as if cut -----------------------------------------

def flipped(full: Path, dest: Path, at: int, bit: int, cut: int | None = None) -> Path:
    data = bytearray(full.read_bytes()[:cut])
    data[at] ^= 1 << bit
    dest.write_bytes(bytes(data))
    return dest


def damage_sites(full: Path) -> dict[str, tuple[int, int]]:
    """Where a flipped bit damages iteration 20's chunk (and the record after it): (byte, bit)."""
    c = chunks(full)[21]  # (chunk 0 holds the run's start)
    at = c.chunk_start_offset
    return {
        "opcode": (at, 3), "length, low bit": (at + 1, 3), "length, bit 20": (at + 3, 4),
        "length, bit 45": (at + 6, 5), "uncompressed size": (at + 9 + 16, 2), "crc": (at + 9 + 24, 0),
        "data": (at + 200, 6), "message index length": (at + c.chunk_length + 1 + 8 + 2, 4),
    }


@pytest.mark.parametrize("cut_after", [None, 30])
def test_a_record_damaged_before_its_end_is_refused_and_left_as_it_is(full, tmp_path, cut_after):
    """Flipping one bit in iteration 20's chunk (its type, its length, its head or data) of a
    40-iteration record made `gaps resume` continue at iteration 20 (or 21): the 20 recorded
    iterations after the damage were discarded and regenerated. Also for a record cut after
    iteration 30 (a crash), where only the chunk CRCs and the record structure can tell."""
    cut = chunks(full)[cut_after + 2].chunk_start_offset + 100 if cut_after else None  # inside the next chunk
    for what, (at, bit) in damage_sites(full).items():
        path = flipped(full, tmp_path / f"damaged-{len(what)}.mcap", at, bit, cut)
        before = path.read_bytes()
        with pytest.raises(ResumeError, match="damaged") as info:
            resume(path, iterations=50)
        assert "offset" in str(info.value), (what, str(info.value))
        with pytest.raises(RecordingError, match="damaged"):
            read_recording(path)
        assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp")), what
        if cut is None:
            assert mcap_reader.check_integrity(path), what


def test_without_iterations_a_damaged_finished_record_is_refused_not_nothing_to_do(full, tmp_path):
    at, bit = damage_sites(full)["data"]
    path = flipped(full, tmp_path / "d.mcap", at, bit)
    done = gaps("resume", str(path), "--no-rerun")
    assert done.returncode == 2 and "CRC check failed in the chunk at offset" in one_line_error(done)
    assert "nothing to do" not in done.stdout


def test_info_and_recheck_report_a_crc_failure(full, tmp_path):
    """`replay info` said 'file: complete' with a bit flipped inside a chunk's data."""
    path = flipped(full, tmp_path / "d.mcap", chunks(full)[26].chunk_start_offset + 200, 6)  # iteration 25
    info = gaps("replay", "info", str(path))
    assert info.returncode == 1 and "file: DAMAGED: CRC check failed in the chunk at offset" in info.stdout
    as_json = gaps("replay", "info", str(path), "--json")
    assert as_json.returncode == 1 and "CRC check failed" in json.loads(as_json.stdout)["damage"]
    recheck = gaps("replay", "recheck", str(path))
    assert recheck.returncode != 0 and "CRC check failed in the chunk" in one_line_error(recheck)
    # In a chunk info reads (iteration 20 decided a split): one line naming the damage.
    at, bit = damage_sites(full)["data"]
    info = gaps("replay", "info", str(flipped(full, path, at, bit)))
    assert info.returncode == 2 and "damaged: CRC check failed in the chunk at offset" in one_line_error(info)
    assert gaps("replay", "info", str(full)).returncode == 0 and mcap_reader.check_integrity(full) == ""


def test_a_flipped_bit_anywhere_is_refused_unless_it_is_in_the_cut_end(full, tmp_path):
    """300 random single-bit flips in random prefixes (cut at a random byte, as kill -9 leaves
    them) and in the whole file: the read is refused, or the flip is in the last, incomplete
    record (the cut end), in a metadata record (no CRC covers those in a file without its
    footer) or in the summary of a cut file (the data before it was checked by the data
    section's CRC); then what is read equals what the unflipped prefix reads."""
    data = full.read_bytes()
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    metadata = [(m.offset, m.offset + m.length) for m in summary.metadata_indexes]
    summary_start = struct.unpack("<BQQQI", data[-37:-8])[2]
    rng = random.Random(19)
    path, refused, accepted = tmp_path / "f.mcap", 0, 0
    for _ in range(300):
        cut = rng.choice([len(data), rng.randrange(chunks(full)[1].chunk_start_offset, len(data))])
        at = rng.randrange(0, cut)
        flipped(full, path, at, rng.randrange(8), cut)
        try:
            got = read_recording(path)
        except RecordingError:
            refused += 1
            continue
        accepted += 1
        assert cut < len(data), f"a complete file with a bit flipped at {at} was read as intact"
        where = re.search(r"record at offset (\d+)", got.problem)
        in_cut_end = where is not None and at >= int(where.group(1))
        assert in_cut_end or at >= summary_start or any(a <= at < b for a, b in metadata), (at, cut, got.problem)
        path.write_bytes(data[:cut])
        plain = read_recording(path)
        assert [i.iteration for i in got.iterations] == [i.iteration for i in plain.iterations]
        for a, b in zip(got.iterations, plain.iterations):
            np.testing.assert_array_equal(a.params_after, b.params_after)
    assert refused > 200 and accepted > 0


def test_a_record_cut_anywhere_in_its_last_chunk_still_resumes_exactly(full, tmp_path):
    """The strict reading must not take a cut for damage: cuts inside the last chunk's head (where
    its length is checked against what is there), its data, its message index and the run's end
    resume to the uninterrupted record."""
    ends = chunks(full)
    last, end = ends[-2], ends[-1]  # iteration 39's chunk, and the run's end
    head = [1, 5, 9, 17, 25, 33, 37, 40, 41, 45, 49, 60]
    offsets = [last.chunk_start_offset + d for d in head + [last.chunk_length // 2, last.chunk_length - 1]]
    offsets += [last.chunk_start_offset + last.chunk_length + d for d in (0, 1, 9, 15, last.message_index_length - 1)]
    offsets += [end.chunk_start_offset + d for d in (0, 3, 41, end.chunk_length - 1)]
    for i, at in enumerate(offsets):
        path = tmp_path / f"cut{i}.mcap"
        path.write_bytes(full.read_bytes()[:at])
        resume(path)
        assert_identical(path, full)


# -- 2, 3, 13 and the Minor's Markdown table: gaps report ------------------------------------------

@pytest.fixture(scope="module")
def three_seeds(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("seeds")
    return [record(folder / f"lqr1d-gaps-seed{s}.mcap", iterations=30, seed=s, eval_episodes=100) for s in range(3)]


def folder_with(tmp_path: Path, records: list[Path], names: list[str] | None = None) -> Path:
    folder = tmp_path / "runs"
    folder.mkdir()
    for i, r in enumerate(records):
        (folder / (names[i] if names else r.name)).write_bytes(r.read_bytes())
    return folder


def test_report_never_writes_through_a_symlink(three_seeds, tmp_path):
    """DIR/report.md, report.csv and a DIR/figures link pointing outside DIR were written through."""
    folder = folder_with(tmp_path, three_seeds)
    outside = tmp_path / "outside"
    outside.mkdir()
    for name in ("report.md", "report.csv", "report.json"):
        (outside / name).write_text("mine")
        (folder / name).symlink_to(outside / name)
    done = gaps("report", str(folder))
    assert done.returncode == 0, done.stderr
    for name in ("report.md", "report.csv", "report.json"):
        assert (outside / name).read_text() == "mine"  # the target is untouched
        assert not (folder / name).is_symlink() and (folder / name).stat().st_size > 100  # the link was replaced
    (outside / "figures").mkdir()
    for f in (folder / "figures").iterdir():
        f.unlink()
    (folder / "figures").rmdir()
    (folder / "figures").symlink_to(outside / "figures")
    before = {p: p.read_bytes() for p in folder.glob("report.*")}
    done = gaps("report", str(folder))
    assert done.returncode == 2 and "symbolic link" in one_line_error(done)
    assert list((outside / "figures").iterdir()) == []
    assert {p: p.read_bytes() for p in folder.glob("report.*")} == before  # nothing written
    # A link at a figure's own name is replaced too, not written through.
    (folder / "figures").unlink()
    (folder / "figures").mkdir()
    (outside / "final-J.png").write_bytes(b"mine")
    (folder / "figures" / "final-J.png").symlink_to(outside / "final-J.png")
    assert gaps("report", str(folder)).returncode == 0
    assert (outside / "final-J.png").read_bytes() == b"mine" and not (folder / "figures" / "final-J.png").is_symlink()


def test_report_of_names_that_are_not_utf8_or_break_a_table(three_seeds, tmp_path):
    """`x\\xff.mcap` was a UnicodeEncodeError traceback with report.md left empty while the CSV and
    JSON were rewritten; a '|' or a newline in a name broke the Markdown table."""
    names = [os.fsdecode(b"x\xff.mcap"), "a|b.mcap", "line\nbreak.mcap"]
    folder = folder_with(tmp_path, three_seeds, names)
    done = subprocess.run([*GAPS, "report", os.fsencode(folder)], capture_output=True, env=ENV, timeout=300)
    assert done.returncode == 0 and b"Traceback" not in done.stderr, done.stderr
    md = (folder / "report.md").read_text(encoding="utf-8")
    runs = [line for line in md.splitlines() if line.startswith("| ") and ".mcap" in line]
    assert len(runs) == 3 and all(line.count(" | ") == 7 for line in runs), runs  # 8 cells each
    assert "x\\xff.mcap" in md and "a\\|b.mcap" in md and "line\\nbreak.mcap" in md
    doc = json.loads((folder / "report.json").read_text())
    assert sorted(os.fsencode(Path(r["path"]).name) for r in doc["runs"]) == sorted(os.fsencode(n) for n in names)


FILL = ("import glob, os, sys, time\n"
        "folder, free, after = sys.argv[1], int(sys.argv[2]), sys.argv[3]\n"
        "while after and not glob.glob(os.path.join(folder, after)):\n"
        "    time.sleep(0.02)\n"
        "fd = os.open(os.path.join(folder, '.filler'), os.O_WRONLY | os.O_CREAT)\n"
        "for block in (1 << 16, 4096, 1):\n"
        "    try:\n"
        "        while True:\n"
        "            os.write(fd, bytes(block))\n"
        "    except OSError:\n"
        "        pass\n"
        "os.ftruncate(fd, max(os.fstat(fd).st_size - free, 0))\n")
FULL = ("No space left on device", "File too large")  # (ENOSPC on the tmpfs, EFBIG under RLIMIT_FSIZE)


def on_a_full_disk(folder: Path, command: list[str], free: int, after: str = "") -> tuple[subprocess.CompletedProcess, Path]:
    """Run the gaps `command` ('{folder}' in it: a copy of `folder`) where only `free` more bytes
    can be written, and return its result and the copy as the command left it. Where a tmpfs can
    be mounted (a private mount namespace), the copy is on a 64 MB tmpfs filled up to `free`
    bytes -- once a file matching `after` appears in it, if given (the disk fills up while the
    command runs); elsewhere the command runs under RLIMIT_FSIZE = `free` (writes past it fail
    with EFBIG, in every process it starts)."""
    left = folder.with_name(folder.name + "-left")
    if not can_mount_tmpfs():
        shutil.copytree(folder, left, symlinks=True)

        def limit() -> None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (free, free))
        done = subprocess.run([*GAPS, *[a.replace("{folder}", str(left)) for a in command]], capture_output=True,
                              text=True, env=ENV, timeout=600, preexec_fn=limit)
        return done, left
    mnt = folder.with_name(folder.name + "-mnt")
    mnt.mkdir()
    work = mnt / "work"
    gaps_command = " ".join(shlex.quote(a.replace("{folder}", str(work))) for a in [*GAPS, *command])
    fill = f"{sys.executable} -c {shlex.quote(FILL)} {work} {free} {shlex.quote(after)}"
    script = (f"mount -t tmpfs -o size=64m tmpfs {mnt} && cp -a {shlex.quote(str(folder))} {work} && "
              + (f"{{ {fill} & }} && " if after else f"{fill} && ")
              + f"{{ {gaps_command}; echo $? > {mnt}.rc; }}; wait; rm -f {work}/.filler; "  # (the exit code off the tmpfs)
              f"cp -a {work} {shlex.quote(str(left))} && echo gaps-exit-code=$(cat {mnt}.rc)")
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, env=ENV, timeout=600)
    stdout, _, code = done.stdout.rpartition("gaps-exit-code=")
    assert code.strip().isdigit(), done.stdout + done.stderr
    return subprocess.CompletedProcess(command, int(code), stdout, done.stderr), left


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() or p.is_symlink()}


def test_report_files_are_written_together_or_not_at_all(three_seeds, tmp_path):
    """On a full disk report.md was left empty while the CSV and JSON were new. Now nothing
    changes, no temporary file stays, exit 74 and one line."""
    folder = folder_with(tmp_path, three_seeds[:1])
    assert gaps("report", str(folder)).returncode == 0
    for r in three_seeds[1:]:  # the next report is longer
        (folder / r.name).write_bytes(r.read_bytes())
    before = snapshot(folder)
    done, left = on_a_full_disk(folder, ["report", "{folder}"], free=4096)
    assert done.returncode == 74 and any(full in one_line_error(done) for full in FULL)
    assert snapshot(left) == before


def test_a_cut_run_is_left_out_of_its_row_and_counted(three_seeds, tmp_path):
    """One seed cut at iteration 12 of 30: the row said 'seeds 3', final J over 2 seeds, batch J
    and 'iterations 24' with the cut run in them, and the CSV did not show it."""
    folder = folder_with(tmp_path, three_seeds)
    cut = folder / "lqr1d-gaps-seed2.mcap"
    cut.write_bytes(cut.read_bytes()[:chunks(three_seeds[2])[13].chunk_start_offset])
    result = report(folder)
    (row,) = result.rows
    whole = [read_recording(p) for p in three_seeds[:2]]
    batch_J = [np.mean([i.J for i in r.iterations][-10:]) for r in whole]
    assert row["seeds"] == 2 and row["cut_runs"] == 1 and row["iterations_mean"] == 30
    assert row["J_last10_mean"] == pytest.approx(np.mean(batch_J), rel=1e-12)
    (csv_row,) = csv.DictReader(open(folder / "report.csv"))
    assert csv_row["seeds"] == "2" and csv_row["cut_runs"] == "1"
    md = (folder / "report.md").read_text()
    assert "| lqr1d | gaps | 2 (+1 cut, left out) |" in md and "lqr1d-gaps-seed2.mcap" in md


# -- 4 to 8 and the Minor's link and size message: gaps sweep ---------------------------------------

SWEEP = ["sweep", "--env", "lqr1d", "--algo", "gaps", "--no-rerun", "--quiet"]


def test_a_disk_that_fills_up_during_a_sweep_is_exit_74_and_sweep_json_says_where_every_run_stands(tmp_path):
    """(It was a traceback, OSError [Errno 28] where sweep.json is written, exit 1, and sweep.json
    said 'running' and 'pending'.) The disk fills up once the first record appears."""
    folder = tmp_path / "sweep"
    folder.mkdir()
    done, left = on_a_full_disk(folder, [*SWEEP, "--seeds", "3", "--workers", "1", "--iterations", "400",
                                         "--eval-episodes", "100", "--out", "{folder}"], free=0, after="*.mcap")
    assert done.returncode == 74, done.stderr
    assert any(full in one_line_error(done) for full in FULL) and "sweep.json says where every run stands" in done.stderr
    doc = json.loads((left / "sweep.json").read_text())
    statuses = [r["status"] for r in doc["runs"]]
    assert "running" not in statuses and statuses.count("pending") >= 1 and doc["counts"]["pending"] >= 1
    for r in doc["runs"]:
        path = left / Path(r["path"]).name
        if r["status"] == "pending":
            assert not path.exists()
        else:  # what the disk held is kept: every complete iteration reads
            got = read_recording(path)
            assert [i.iteration for i in got.iterations] == list(range(len(got.iterations)))
            assert r["status"] != "done" or got.complete
    assert not [p.name for p in left.iterdir() if p.name.startswith(".")]  # no reserve, no temporary file


def test_a_second_sweep_into_the_same_folder_is_refused(tmp_path):
    """Two sweeps on one --out both exited 1 and sweep.json said 3 runs 'failed' while all 6
    records were complete."""
    out = tmp_path / "out"
    first = subprocess.Popen([*GAPS, *SWEEP, "--seeds", "2", "--workers", "1", "--iterations", "3000",
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        deadline = time.monotonic() + 120
        while not (out / "lqr1d-gaps-seed0.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        second = gaps(*SWEEP, "--seeds", "2", "--workers", "1", "--iterations", "3000", "--out", str(out))
        assert second.returncode == 2 and "another gaps sweep is writing into" in one_line_error(second)
    finally:
        first.send_signal(signal.SIGINT)  # (it stops after the iteration)
        first.communicate(timeout=120)
    assert first.returncode == 130
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["counts"]["failed"] == 0 and "earlier_command_lines" not in doc


@pytest.mark.parametrize("content", ["[" * 100_000 + "]" * 100_000, '{"command_line": "gaps sweep A", "runs": 5}'])
def test_a_broken_sweep_json_is_moved_aside_saying_so_and_its_command_lines_kept(content, tmp_path):
    """('['*1e5 + ']'*1e5 was a RecursionError traceback; a file of other types was started afresh,
    its command lines gone.)"""
    (tmp_path / "sweep.json").write_text(content)
    done = gaps(*SWEEP[:-1], "--seeds", "1", "--iterations", "2", "--out", str(tmp_path))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    (aside,) = tmp_path.glob("sweep.json.broken-*")
    assert aside.read_text() == content and f"moved to {aside.name}" in done.stderr
    doc = json.loads((tmp_path / "sweep.json").read_text())
    assert doc["counts"]["done"] == 1
    if "gaps sweep A" in content:
        assert doc["earlier_command_lines"] == ["gaps sweep A"]


def test_a_sweep_json_that_is_a_link_a_fifo_or_huge_is_not_read(tmp_path):
    """(sweep.json -> /dev/zero was read to 3.8 GB.) Under a 2 GB address-space limit, so that
    reading it would fail rather than fill the memory."""
    def two_gb() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    args = [*SWEEP, "--seeds", "1", "--iterations", "2", "--out", str(tmp_path)]
    (tmp_path / "sweep.json").symlink_to("/dev/zero")
    done = gaps(*args, preexec_fn=two_gb)
    assert done.returncode == 2 and "sweep.json is a symbolic link" in one_line_error(done)
    assert os.readlink(tmp_path / "sweep.json") == "/dev/zero" and not list(tmp_path.glob("*.mcap"))
    (tmp_path / "sweep.json").unlink()
    os.mkfifo(tmp_path / "sweep.json")
    done = gaps(*args, preexec_fn=two_gb, timeout=60)
    assert done.returncode == 2 and "not a regular file" in one_line_error(done)
    (tmp_path / "sweep.json").unlink()
    with open(tmp_path / "sweep.json", "wb") as f:  # sparse: 3 GB that take no room
        f.truncate(3 << 30)
    done = gaps(*args, preexec_fn=two_gb)
    assert done.returncode == 0, done.stderr
    assert "more than a sweep.json holds" in done.stderr and len(list(tmp_path.glob("sweep.json.broken-*"))) == 1


def test_a_huge_worker_count_is_refused_before_anything_is_written(tmp_path):
    """(--workers 99999999999999999999 was an OverflowError traceback, sweep.json left 'pending'.)"""
    for workers in ("99999999999999999999", "5000"):
        done = gaps(*SWEEP, "--seeds", "1", "--iterations", "2", "--workers", workers, "--out", str(tmp_path / "o"))
        assert done.returncode == 2 and "--workers must be in 1..4096" in one_line_error(done)
    assert not (tmp_path / "o" / "sweep.json").exists()


def pids_alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":  # (a zombie has ended)
                    alive.append(pid)
        except OSError:
            pass
    return alive


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
def test_a_worker_ends_soon_after_its_sweep_is_killed_even_inside_a_long_evaluation(tmp_path):
    """An orphaned worker (own session, stopping only between iterations) went on for 9.5 minutes
    with --eval-episodes 10^12. Here the sweep is killed (-9) while its worker evaluates 10^7
    episodes of horizon 100 (minutes of work); the worker must be gone within 20 s."""
    out = tmp_path / "out"
    sweep = subprocess.Popen([*GAPS, *SWEEP, "--algo", "gpomdp", "--seeds", "1", "--workers", "1", "--iterations",
                              "2", "--horizon", "100", "--eval-episodes", "10000000", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV)
    worker = None
    try:
        record, marker = out / "lqr1d-gpomdp-seed0.mcap", out / "lqr1d-gpomdp-seed0.mcap.running"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the record holds both iterations: it is evaluating
            try:
                if len(read_recording(record).iterations) == 2 and marker.exists():
                    worker = json.loads(marker.read_text())["pid"]
                    break
            except (RecordingError, ValueError):
                pass
            time.sleep(0.05)
        assert worker is not None and pids_alive([worker])
        time.sleep(1.0)  # well inside the evaluation
        sweep.kill()
        sweep.communicate(timeout=60)
        deadline = time.monotonic() + 20
        while pids_alive([worker]) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not pids_alive([worker]), "the orphaned worker still runs"
        assert len(read_recording(record).iterations) == 2  # the record is as the kill left it
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.communicate()
        if worker is not None and pids_alive([worker]):
            os.kill(worker, signal.SIGKILL)


def test_a_dangling_link_at_a_record_path_is_refused_and_force_replaces_it(tmp_path):
    """It said 'created by another process meanwhile', and --force did not fix it."""
    out = tmp_path / "out"
    out.mkdir()
    link = out / "lqr1d-gaps-seed0.mcap"
    link.symlink_to(tmp_path / "nowhere.mcap")
    args = [*SWEEP, "--seeds", "1", "--iterations", "3", "--out", str(out)]
    done = gaps(*args)
    assert done.returncode == 2 and "symbolic link to a missing file" in one_line_error(done)
    assert link.is_symlink() and "--force" in done.stderr
    done = gaps(*args, "--force")
    assert done.returncode == 0, done.stderr
    assert not link.is_symlink() and len(read_recording(link).iterations) == 3
    assert not (tmp_path / "nowhere.mcap").exists()  # replaced, not written through


def test_the_sweep_states_small_sizes_in_units_that_show_them(tmp_path):
    """On a small disk the sweep said '0.0 GB ... 0.0 GB free'."""
    from replay.sweep import _size

    assert [_size(n) for n in (0, 870, 2_345, 12_400_000, 3.2e9)] == ["0 bytes", "870 bytes", "2.35 kB", "12.4 MB",
                                                                       "3.2 GB"]
    done = subprocess.run([*GAPS, "sweep", "--env", "lqr1d", "--algo", "gaps", "--no-rerun", "--seeds", "1",
                           "--iterations", "3", "--out", str(tmp_path)], capture_output=True, text=True, env=ENV,
                          timeout=300)
    assert re.search(r"projected record size [0-9.]+ kB", done.stderr), done.stderr


# -- 9, 10 and the Minor's disk projection: gaps train ---------------------------------------------

def test_an_evaluation_too_large_to_be_useful_is_refused(tmp_path):
    """gaps train --eval-episodes 1e12 was accepted (replay evaluate caps at 1e7): its memory grew
    8 MB/s. Refused as replay evaluate refuses it, before anything is written."""
    from gaps import ConfigError

    with pytest.raises(ConfigError, match="eval_episodes must be <= 10000000"):
        Config(eval_episodes=10**12).validate()
    Config(eval_episodes=10**7).validate()
    done = gaps("train", "--eval-episodes", 10**12, "--iterations", 2, "--out", tmp_path / "r")
    assert done.returncode == 2 and "eval_episodes must be <= 10000000" in one_line_error(done)
    assert list(tmp_path.iterdir()) == []


def test_a_sigma_whose_square_overflows_is_refused_and_an_overflowing_j_star_is_not_computable(tmp_path):
    """--sigma 1e155 trained, then OverflowError in lqr_exact (J* of the Rerun view), exit 1 and a
    record without /run/finished."""
    done = gaps("train", "--sigma", "1e155", "--iterations", 2, "--out", tmp_path / "r")
    assert done.returncode == 2 and "sigma must be <= 1e+150" in one_line_error(done) and not list(tmp_path.iterdir())
    from gaps.envs import make_env
    from gaps.lqr_exact import NotComputable, best_linear_policy, expected_return

    env = make_env("lqr1d")
    for sigma in (1e154, 1e200):  # (1e200: Python's float raised OverflowError; 1e154: numpy's inf)
        with pytest.raises(NotComputable, match="not computable in float64"):
            expected_return(env, [[0.0]], sigma, 10, 0.9)
        with pytest.raises(NotComputable, match="not computable in float64"):
            best_linear_policy(env, sigma, 10, 0.9)
    assert np.isfinite(best_linear_policy(env, 1e150, 10, 0.9)[1])  # (its line search steps back from overflows)
    # The Rerun view's J* line (where the OverflowError was): no line where J* is not computable.
    from dataclasses import replace

    from recorders.rerun_recorder import _j_star

    resolved = Config().resolved()
    assert _j_star(replace(resolved, sigma=1e155)) is None and _j_star(replace(resolved, sigma=1e154)) is None
    # The largest sigma allowed trains to a finished record, with its view, and says J*.
    done = gaps("train", "--sigma", "1e150", "--iterations", 2, "--eval-episodes", 10, "--out", tmp_path / "big")
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert re.search(r"J of the best linear policy, exact: -1\.92\d*e\+301", done.stdout), done.stdout
    with open_run(tmp_path / "big.mcap") as run:
        assert run.complete and run.finished.reason == "iterations"


def test_gaps_train_warns_when_the_run_would_not_fit_on_the_disk(tmp_path):
    """(--iterations 4e9 wrote 20 MB/s with no word of where that ends.)"""
    proc = subprocess.Popen([*GAPS, "train", "--iterations", "4000000000", "--no-rerun", "--out", str(tmp_path / "r")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if "warning" in line or len(lines) > 200:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    assert re.search(r"would need about [0-9.e+]+ GB more and .* GB free", lines[-1]), lines


# -- 11. stale temporaries ---------------------------------------------------------------------------

def test_a_resume_killed_during_its_copy_leaves_a_temporary_that_the_next_writer_removes(tmp_path):
    """`.r.mcap.<hex>.tmp` stayed after every kill -9 during resume's copy (7 of 7), and later
    resumes never removed it. A live writer's temporary file is never touched."""
    full = record(tmp_path / "full.mcap", iterations=300)
    path = tmp_path / "r.mcap"
    path.write_bytes(full.read_bytes()[:chunks(full)[251].chunk_start_offset])  # 250 iterations to copy
    for _ in range(10):  # (the copy takes a moment: the kill lands inside it)
        proc = subprocess.Popen([*GAPS, "resume", str(path), "--no-rerun", "--quiet"], env=ENV,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".r.mcap.*.tmp")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        proc.kill()
        proc.wait()
        if list(tmp_path.glob(".r.mcap.*.tmp")):
            break
        path.write_bytes(full.read_bytes()[:chunks(full)[251].chunk_start_offset])  # it finished: again
    stale = list(tmp_path.glob(".r.mcap.*.tmp"))
    assert stale, "the kill never landed inside the copy"
    resume(path)
    assert_identical(path, full)
    assert not list(tmp_path.glob(".*.tmp"))
    # A temporary file its writer still holds is left alone.
    live = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom recorders.output import OutputFile\n"
                             "out = OutputFile.create(sys.argv[1])\nout.write(b'mine')\nprint(out.temp_path, flush=True)\n"
                             "time.sleep(120)", str(tmp_path / "x.mcap")], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        theirs = Path(live.stdout.readline().strip())
        ours = OutputFile.create(tmp_path / "x.mcap")
        ours.write(b"ours")
        ours.close()  # (never published: removed)
        assert sorted(tmp_path.glob(".*.tmp")) == [theirs] and theirs.read_bytes() == b"mine"
    finally:
        live.kill()
        live.wait()


# -- 14, 15: export and memory -----------------------------------------------------------------------

def test_export_on_a_full_disk_leaves_nothing_and_the_retry_works(full, tmp_path):
    """Exit 74 and one line, but a 0-byte file remained and the retry was refused with 'exists';
    --csv EXISTING_DIR said 'use --force'."""
    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "run.mcap").write_bytes(full.read_bytes())
    done, left = on_a_full_disk(folder, ["replay", "export", "{folder}/run.mcap", "--csv", "{folder}/table.csv"],
                                free=0)
    assert done.returncode == 74 and any(x in one_line_error(done) for x in FULL) and "nothing was written" in done.stderr
    assert sorted(p.name for p in left.iterdir()) == ["run.mcap"]
    again = gaps("replay", "export", left / "run.mcap", "--csv", left / "table.csv")
    assert again.returncode == 0 and len((left / "table.csv").read_text().splitlines()) == 41
    (left / "a-folder").mkdir()
    done = gaps("replay", "export", left / "run.mcap", "--csv", left / "a-folder")
    assert done.returncode == 2 and "is a directory; give a file name" in one_line_error(done)


def address_space(limit: int):
    return lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def test_whatif_that_would_not_fit_is_refused_saying_how_much_it_needs(full):
    """--grid 1000000 (accepted) crossed 4 GB in 8 s (about 13 GB projected). Here under a 3 GB
    address-space limit: refused at once, naming the need; a grid that fits still runs."""
    done = gaps("replay", "whatif", full, "--search", 0, "--grid", 1_000_000, preexec_fn=address_space(3 << 30))
    line = one_line_error(done)
    assert done.returncode == 2 and re.search(r"would need about 1[0-9.]* GB of memory and [0-9.]+ GB fit here", line)
    assert "RLIMIT_AS" in line and "at most about" in line
    assert gaps("replay", "whatif", full, "--search", 0, "--grid", 2000, preexec_fn=address_space(3 << 30)).returncode == 0


def test_calibrate_memory_is_bounded_and_chunking_changes_nothing(full, monkeypatch):
    """--draws 100000 (accepted) crossed 4 GB in 7 s: every draw of a search was evaluated at once.
    Under a 1.25 GB address-space limit 20000 draws (1.5 GB at once) now run; and the null counts
    are the same whether the draws go 1 or all at a time."""
    import replay.calibrate as calibrate
    from replay.run import open_run

    done = gaps("replay", "calibrate", full, "--draws", 20000, preexec_fn=address_space(1250 << 20))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    with open_run(full) as run:
        counts = {}
        for chunk_elements in (1, 10**12):
            monkeypatch.setattr(calibrate, "CHUNK_ELEMENTS", chunk_elements)
            for null in calibrate.NULLS:
                for test in ("angles", "inner-product"):
                    c = calibrate.calibrate(run, null, 300, seed=3, split_test=test)
                    counts.setdefault((null, test), []).append([s.null_valid for s in c.searches])
    for key, (one, whole) in counts.items():
        for a, b in zip(one, whole):
            np.testing.assert_array_equal(a, b, err_msg=str(key))


# -- 16. Ray: an address that does not answer, and nothing left behind ------------------------------

def test_a_ray_address_that_accepts_but_never_answers_is_refused_within_5_s(tmp_path):
    """A local listener (127.0.0.1) that accepts connections and never replies: Ray took 21 s to
    refuse it. The sweep asks for the gRPC handshake a Ray head answers at once."""
    import socket

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    accepted = []
    stop = [False]

    def accept() -> None:
        listener.settimeout(0.2)
        while not stop[0]:
            try:
                accepted.append(listener.accept()[0])
            except OSError:
                pass

    import threading

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        address = f"127.0.0.1:{listener.getsockname()[1]}"
        t0 = time.monotonic()
        done = gaps(*SWEEP, "--seeds", 1, "--iterations", 2, "--executor", "ray", "--ray-address", address,
                    "--out", tmp_path / "o", timeout=120)
        took = time.monotonic() - t0
        assert done.returncode == 2 and "it does not answer (nothing within 5 s)" in one_line_error(done)
        assert accepted, "the check did connect"
        print(f"refused in {took:.1f} s (the process, with its start-up)")
    finally:
        stop[0] = True
        thread.join()
        for c in accepted:
            c.close()
        listener.close()
    assert not (tmp_path / "o").exists()


def descendants(pid: int) -> set[int]:
    """Every process under `pid` (read from /proc here, independently of replay.reaper)."""
    parents = {}
    for name in os.listdir("/proc"):
        try:
            with open(f"/proc/{name}/stat") as f:
                parents[int(name)] = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError):
            continue
    tree, grew = {pid}, True
    while grew:
        grew = False
        for p, parent in parents.items():
            if parent in tree and p not in tree:
                tree.add(p)
                grew = True
    return tree - {pid}


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
def test_no_ray_process_outlives_a_killed_sweep(tmp_path):
    """ray::DashboardAgent and ray::RuntimeEnvAgent outlived a kill -9 of the sweep by 35-80 s. A
    local Ray instance on 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0); all of its processes
    must be gone within 15 s of the kill."""
    out = tmp_path / "o"
    sweep = subprocess.Popen([*GAPS, *SWEEP, "--algo", "gpomdp", "--seeds", "1", "--workers", "1", "--iterations",
                              "200000", "--executor", "ray", "--out", str(out)], env=ENV,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tree: set[int] = set()
    try:
        deadline = time.monotonic() + 180
        while not (out / "lqr1d-gpomdp-seed0.mcap").exists() and time.monotonic() < deadline and sweep.poll() is None:
            time.sleep(0.1)
        tree = descendants(sweep.pid)
        assert len(tree) >= 4, tree  # gcs_server, raylet, its agents, the task's worker, the reaper ...
        sweep.kill()
        sweep.wait()
        deadline = time.monotonic() + 15
        while pids_alive(tree) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not pids_alive(tree), [open(f"/proc/{p}/cmdline").read()[:80] for p in pids_alive(tree)]
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
        for p in pids_alive(tree):
            os.kill(p, signal.SIGKILL)
