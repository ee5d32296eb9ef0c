"""The committed sample recording stays readable, consistent, and reproducible by the current code.

If `test_current_code_reproduces_the_sample` fails, training no longer produces the same run
for the same config and seed: either that is a regression, or an intended change of the
algorithm — then regenerate the sample with `make sample` and say why in the commit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import assert_same

from gaps import ListRecorder, train
from gaps.events import IterationDone, RunFinished, RunStarted, SplitApplied, SplitSearched
from recorders.mcap_reader import read_recording

SAMPLE = Path(__file__).resolve().parent.parent / "recordings" / "sample-lqr1d-gaps.mcap"


def test_sample_is_small_and_reads_completely():
    assert SAMPLE.stat().st_size < 2_000_000
    rec = read_recording(SAMPLE)
    assert rec.complete and rec.problem == ""
    started = rec.of(RunStarted)[0]
    assert started.config.env == "lqr1d" and started.config.algo == "gaps"
    assert rec.metadata["gaps.run"]["format_version"] == "1"
    iterations = rec.of(IterationDone)
    assert [e.iteration for e in iterations] == list(range(started.config.iterations))
    assert len(rec.of(SplitApplied)) >= 2
    assert rec.of(RunFinished)[0].reason == "iterations"


def test_sample_is_internally_consistent():
    rec = read_recording(SAMPLE)
    iterations = rec.of(IterationDone)
    for prev, nxt in zip(iterations, iterations[1:]):
        np.testing.assert_array_equal(prev.params_after, nxt.params_before)
    for split in rec.of(SplitApplied):
        it = iterations[split.iteration]
        block = it.grad_mean[split.region]
        np.testing.assert_allclose(split.grad_left + split.grad_right, [block], rtol=1e-10)
        search = [s for s in rec.of(SplitSearched) if s.iteration == split.iteration][-1]
        assert search.result.found and search.result.threshold == split.threshold
        assert split.partition.n_regions == it.n_regions_after


def test_current_code_reproduces_the_sample():
    rec = read_recording(SAMPLE)
    live = ListRecorder()
    train(rec.of(RunStarted)[0].config, live)
    assert len(live.events) == len(rec.events)
    for i, (a, b) in enumerate(zip(live.events, rec.events)):
        assert_same(a, b, f"event {i} ({type(a).__name__})")


def test_current_code_reproduces_the_sample_byte_for_byte(tmp_path):
    """Every message on every topic but the wall clock: the same bytes and log/publish times."""
    from mcap.reader import make_reader

    from recorders.mcap_recorder import McapRecorder
    from recorders.schema import WALL_CLOCK_TOPIC

    def messages(path):
        with open(path, "rb") as f:
            out: dict[str, list] = {}
            for _, channel, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
                if channel.topic != WALL_CLOCK_TOPIC:
                    out.setdefault(channel.topic, []).append((m.log_time, m.publish_time, m.data))
            return out

    config = read_recording(SAMPLE).of(RunStarted)[0].config
    recorder = McapRecorder(tmp_path / "again.mcap", command_line=["test"])
    train(config, recorder)
    recorder.close()
    assert messages(tmp_path / "again.mcap") == messages(SAMPLE)
