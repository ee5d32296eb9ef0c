"""The MCAP record: round trip, independent reading, determinism, crash safety, CLI."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import assert_same, wait_for_iterations

from gaps import Config, ListRecorder, train
from gaps.events import IterationDone, RunFinished, SplitApplied, SplitSearched, Tee
from recorders.mcap_reader import RecordingError, read_recording
from recorders.mcap_recorder import McapRecorder, RecordingExists
from recorders.schema import CLASSES, TOPICS, WALL_CLOCK_TOPIC, FormatError, decode_array, encode_array

REPO = Path(__file__).resolve().parent.parent
GAPS_CLI = [sys.executable, "-m", "replay.cli"]


def record_run(path, config: Config, **recorder_options):
    events = ListRecorder()
    recorder = McapRecorder(path, command_line=["test"], **recorder_options)
    try:
        train(config, Tee(events, recorder))
    finally:
        recorder.close()
    return events.events


@pytest.fixture(scope="module")
def lqr2d_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "lqr2d.mcap"
    events = record_run(path, Config(env="lqr2d", algo="gaps", iterations=60, seed=0))
    return path, events


def test_round_trip_is_bit_identical(lqr2d_run):
    path, events = lqr2d_run
    assert any(isinstance(e, SplitApplied) for e in events)  # splits are covered
    rec = read_recording(path)
    assert rec.complete and rec.problem == ""
    assert len(rec.events) == len(events)
    for i, (a, b) in enumerate(zip(events, rec.events)):
        assert_same(a, b, f"event {i} ({type(a).__name__})")
    run = rec.metadata["gaps.run"]
    assert run["format_version"] == "1" and run["seed"] == "0" and run["record_dtype"] == "float64"
    assert run["command_line"] == "test" and "git_commit" in run and "git_dirty" in run
    assert rec.metadata["gaps.versions"]["numpy"] == np.__version__
    assert rec.metadata["gaps.versions"]["mujoco"] == mujoco.__version__
    assert [w[0] for w in rec.wall_clock] == ["start"] + ["iteration"] * 60 + ["finish"]


def test_independent_read_with_plain_mcap_and_protobuf(lqr2d_run):
    """No project code: the file describes itself."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path, events = lqr2d_run
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        # (/split/batch: only pooled searches of a run with --record-batches searches write it)
        assert topics == {t: f"gaps.record.v1.{kind}" for t, kind in TOPICS.items() if t != "/split/batch"}
        assert all(s.encoding == "protobuf" for s in summary.schemas.values())
        counts: dict[str, int] = {}
        first_states = None
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert message.log_time == message.publish_time
            if channel.topic == "/iteration/batch" and first_states is None:
                a = decoded.states
                first_states = np.frombuffer(a.data, dtype=np.dtype(a.dtype)).reshape(tuple(a.shape))
            if channel.topic == "/iteration/scalars":
                assert message.log_time == (decoded.iteration + 1) * 1_000_000_000
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    iterations = [e for e in events if isinstance(e, IterationDone)]
    assert counts["/iteration/scalars"] == counts["/iteration/batch"] == len(iterations)
    assert counts["/split/search"] == sum(isinstance(e, SplitSearched) for e in events)
    np.testing.assert_array_equal(first_states, iterations[0].batch.states)
    assert set(metadata) == {"gaps.run", "gaps.versions", "gaps.platform"}


def test_rerun_mcap_check_accepts_the_file(lqr2d_run):
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    assert rerun, "the rerun CLI (from rerun-sdk) is not installed"
    result = subprocess.run([rerun, "mcap", "check", str(lqr2d_run[0])], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def _content(path: Path) -> tuple[dict, dict]:
    """Per topic, the (log_time, publish_time, bytes) of every message; and the metadata records."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        per_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            per_topic.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
        return per_topic, {m.name: dict(m.metadata) for m in reader.iter_metadata()}


def test_same_config_and_seed_give_identical_bytes(tmp_path):
    cfg = Config(env="lqr1d", algo="gaps", iterations=40, seed=5)
    record_run(tmp_path / "a.mcap", cfg)
    record_run(tmp_path / "b.mcap", cfg)
    record_run(tmp_path / "c.mcap", Config(env="lqr1d", algo="gaps", iterations=40, seed=6))
    a, meta_a = _content(tmp_path / "a.mcap")
    b, meta_b = _content(tmp_path / "b.mcap")
    c, _ = _content(tmp_path / "c.mcap")
    assert a.keys() == b.keys() and WALL_CLOCK_TOPIC in a
    for topic in a:
        if topic != WALL_CLOCK_TOPIC:
            assert a[topic] == b[topic], topic
    assert a[WALL_CLOCK_TOPIC] != b[WALL_CLOCK_TOPIC]  # the clock is the only difference...
    assert meta_a == meta_b
    assert a["/iteration/batch"][0] != c["/iteration/batch"][0]  # ...and the seed matters


def test_float32_record_dtype(tmp_path):
    path = tmp_path / "f32.mcap"
    events = record_run(path, Config(env="lqr1d", algo="gaps", iterations=15, seed=0), record_dtype="float32")
    rec = read_recording(path)
    assert rec.metadata["gaps.run"]["record_dtype"] == "float32"
    for a, b in zip([e for e in events if isinstance(e, IterationDone)], rec.iterations):
        assert b.batch.states.dtype == np.float32 and b.batch.actions.dtype == np.float32
        np.testing.assert_array_equal(b.batch.states, a.batch.states.astype(np.float32))
        np.testing.assert_array_equal(b.batch.rewards, a.batch.rewards)  # full precision
        np.testing.assert_array_equal(b.params_after, a.params_after)


def test_refuses_to_overwrite(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(RecordingExists):
        McapRecorder(path)
    assert path.read_bytes() == b"precious"
    McapRecorder(path, force=True).close()  # never started: the old file is only replaced by a run that starts
    assert path.read_bytes() == b"precious"
    record_run(path, Config(env="lqr1d", iterations=2), force=True)
    assert read_recording(path).complete


def test_cli_writes_refuses_and_forces(tmp_path):
    out = tmp_path / "run"
    args = [*GAPS_CLI, "train", "--iterations", "12", "--quiet", "--out", str(out)]
    first = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    assert str(out) + ".mcap" in first.stdout and (tmp_path / "run.mcap").exists()
    before = (tmp_path / "run.mcap").read_bytes()
    again = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr and "Traceback" not in again.stderr
    assert (tmp_path / "run.mcap").read_bytes() == before
    forced = subprocess.run([*args, "--force"], capture_output=True, text=True, timeout=120)
    assert forced.returncode == 0
    missing = subprocess.run([*GAPS_CLI, "train", "--out", str(tmp_path / "no" / "such" / "dir")],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_cli_default_path_is_under_recordings(tmp_path):
    result = subprocess.run([*GAPS_CLI, "train", "--iterations", "3", "--quiet", "--seed", "9"],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr
    files = list((tmp_path / "recordings").glob("lqr1d-gaps-seed9-*.mcap"))
    assert len(files) == 1 and read_recording(files[0]).complete


def _start_long_run(out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*GAPS_CLI, "train", "--env", "lqr2d", "--iterations", "1000000", "--quiet", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )



def test_sigkill_leaves_every_completed_iteration_readable(tmp_path):
    out = tmp_path / "killed.mcap"
    proc = _start_long_run(out)
    try:
        seen = wait_for_iterations(out, 30)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    rec = read_recording(out)
    assert not rec.complete and "cut short" in rec.problem
    got = rec.iterations
    assert len(got) >= seen
    assert [e.iteration for e in got] == list(range(len(got)))
    # Each recovered iteration equals the same iteration of an uninterrupted run.
    reference = ListRecorder()
    train(Config(env="lqr2d", iterations=len(got), seed=0), reference)
    for a, b in zip(reference.of(IterationDone), got):
        assert_same(a, b, f"iteration {a.iteration}")


def test_ctrl_c_finishes_the_file(tmp_path):
    out = tmp_path / "interrupted.mcap"
    proc = _start_long_run(out)
    try:
        wait_for_iterations(out, 10)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert "interrupted after" in stderr and "Traceback" not in stderr
    rec = read_recording(out)
    assert rec.complete and rec.problem == ""
    finished = rec.of(RunFinished)
    assert len(finished) == 1 and finished[0].reason == "interrupted"
    assert finished[0].iterations == len(rec.iterations)


def test_crafted_arrays_are_rejected_before_allocation():
    ok = encode_array(np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(decode_array(ok), np.arange(6.0).reshape(2, 3))
    huge = CLASSES["Array"](dtype="<f8", shape=[1 << 40, 1 << 20], data=b"")
    with pytest.raises(FormatError, match="exceeds"):
        decode_array(huge)
    short = CLASSES["Array"](dtype="<f8", shape=[10], data=b"\0" * 8)
    with pytest.raises(FormatError, match="needs 80 bytes"):
        decode_array(short)
    for dtype in ("|O", "<U4", "V8"):
        with pytest.raises(FormatError, match="not allowed"):
            decode_array(CLASSES["Array"](dtype=dtype, shape=[1], data=b"\0" * 8))


def test_not_a_recording(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_recording(bogus)
    with pytest.raises(RecordingError, match="cannot open"):
        read_recording(tmp_path / "missing.mcap")


def test_any_truncation_reads_a_prefix_of_complete_iterations(tmp_path):
    path = tmp_path / "full.mcap"
    record_run(path, Config(env="lqr1d", algo="gaps", iterations=12, seed=0))
    data = path.read_bytes()
    full = len(read_recording(path).iterations)
    cut_path = tmp_path / "cut.mcap"
    rng = np.random.default_rng(np.random.SeedSequence(11))
    last = -1
    for cut in sorted(set(rng.integers(100, len(data), 60).tolist()) | {len(data) - 1}):
        cut_path.write_bytes(data[:cut])
        try:
            rec = read_recording(cut_path)
        except RecordingError as e:
            assert "no /run/started" in str(e)  # cut inside the first chunk
            continue
        got = [e.iteration for e in rec.iterations]
        assert got == list(range(len(got))) and not rec.complete and rec.problem
        assert len(got) >= last  # a longer prefix never yields fewer iterations
        last = len(got)
    assert last == full  # one byte short of the end: every iteration is there


def test_flipped_byte_is_a_crc_error(tmp_path):
    path = tmp_path / "crc.mcap"
    record_run(path, Config(env="lqr1d", algo="gaps", iterations=5, seed=0))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the data section
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="CRC"):
        read_recording(path)


def test_round_trip_with_adam_state_keeps_0d_arrays(tmp_path):
    path = tmp_path / "adam.mcap"
    events = record_run(path, Config(env="lqr1d", algo="gpomdp", iterations=5, seed=0))
    rec = read_recording(path)
    for a, b in zip(events, rec.events):
        assert_same(a, b)
    t = rec.iterations[-1].optimizer_state["t"]
    assert t.shape == () and int(t) == 5
