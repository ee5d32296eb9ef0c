"""The Rerun view (recorders.rerun_recorder, recorders.rerun_view): read the .rrd back and check it
against the MCAP record and the final policy; live and converted files hold the same data."""

from __future__ import annotations

import math
import os
import subprocess
import time
import urllib.request
from pathlib import Path

os.environ.setdefault("CI", "1")  # the rerun CLI sends no usage analytics when CI is set (there is no other switch)

import numpy as np
import pytest
import rerun.chunk as rc

from gaps import Config, train
from gaps.events import Tee
from recorders.mcap_reader import read_recording
from recorders.mcap_recorder import McapRecorder
from recorders.rerun_recorder import RecordingExists, RerunRecorder, clipped_boxes, rerun_path_for
from recorders.rerun_view import resolve_rrd, rerun_cli, to_rerun, view, web_command, web_url, _free_port

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
COMMAND = ["gaps", "train", "--test"]
CLI_ENV = {**os.environ, "CI": "1"}


def run(folder: Path, name: str, **config):
    """A small run written to NAME.mcap and NAME.rrd through one Tee, as `gaps train` does."""
    mcap, rrd = folder / f"{name}.mcap", folder / f"{name}.rrd"
    result = train(Config(seed=0, **config), Tee(McapRecorder(mcap, command_line=COMMAND),
                                                 RerunRecorder(rrd, command_line=COMMAND, flush_seconds=None)))
    return result, mcap, rrd


@pytest.fixture(scope="module")
def lqr1d(tmp_path_factory):
    return run(tmp_path_factory.mktemp("rerun"), "lqr1d", env="lqr1d", algo="gaps", iterations=60)


@pytest.fixture(scope="module")
def lqr2d(tmp_path_factory):
    return run(tmp_path_factory.mktemp("rerun"), "lqr2d", env="lqr2d", algo="gaps", iterations=40,
               max_epoch_iterations=10, expansion_retries=5)


def table(rrd: Path, entity: str, index: str = "iteration"):
    """The dataframe reader (rerun-sdk[catalog]) over one entity, as an arrow table sorted by `index`."""
    store = rc.RrdReader(rrd).store().stream().collect()
    t = store.reader(index, contents=entity).to_arrow_table()
    return t.sort_by(index)


def column(t, entity: str, component: str) -> list:
    return t.column(f"{entity}:{component}").to_pylist()


def rows(rrd: Path) -> list:
    """Every row of the recording store, chunk boundaries and row ids left out, in a canonical order."""

    def canon(v):
        if isinstance(v, float) and math.isnan(v):
            return "NaN"
        if isinstance(v, list):
            return tuple(canon(x) for x in v)
        return v

    out = []
    for chunk in rc.RrdReader(rrd).stream():
        for r in chunk.to_record_batch().to_pylist():
            r.pop("rerun.controls.RowId")
            r.pop("log_time", None)
            out.append((chunk.entity_path, tuple(sorted((k, canon(v)) for k, v in r.items()))))
    return sorted(out, key=repr)


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, env=CLI_ENV,
                          timeout=120)


def test_j_series_equals_the_mcap_j_per_iteration(lqr1d):
    result, mcap, rrd = lqr1d
    t = table(rrd, "/metrics/J")
    mcap_j = [e.J for e in read_recording(mcap).iterations]
    assert t.column("iteration").to_pylist() == list(range(60))
    assert [v[0] for v in column(t, "/metrics/J", "Scalars:scalars")] == mcap_j == list(result.J)
    # the epoch timeline is on every row too
    assert t.column("epoch").to_pylist()[-1] == result.n_splits


def test_partition_at_the_last_iteration_is_the_final_policy(lqr1d):
    result, mcap, rrd = lqr1d
    final = result.policy.partition
    t = table(rrd, "/partition")
    last = t.slice(t.num_rows - 1)
    for name in ("axis", "left", "right", "region"):
        assert column(last, "/partition", f"gaps.Partition:{name}")[0] == getattr(final, name).tolist(), name
    thresholds = column(last, "/partition", "gaps.Partition:threshold")[0]
    assert [math.nan if v is None else v for v in thresholds] == pytest.approx(final.threshold.tolist(), nan_ok=True)
    low, high = final.boxes()
    assert column(last, "/partition", "gaps.Partition:low")[0] == low.ravel().tolist()

    # The drawn regions at the last iteration: the final boxes clipped to the visited states, and the final means.
    boxes = table(rrd, "/state/plot/regions")
    assert boxes.column("iteration").to_pylist()[-1] == 59
    centers = np.array(column(boxes, "/state/plot/regions", "Boxes2D:centers")[-1])
    half = np.array(column(boxes, "/state/plot/regions", "Boxes2D:half_sizes")[-1])
    events = read_recording(mcap).iterations
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive].astype(np.float32) for e in events])
    lo, hi = clipped_boxes(low, high, visited.min(axis=0), visited.max(axis=0))
    np.testing.assert_allclose(centers[:, 0] - half[:, 0], lo[:, 0].astype(np.float32), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(centers[:, 0] + half[:, 0], hi[:, 0].astype(np.float32), rtol=1e-6, atol=1e-6)
    labels = column(boxes, "/state/plot/regions", "Boxes2D:labels")[-1]
    assert labels == [f"r{m}: {v:.3g}" for m, v in enumerate(result.policy.theta[:, 0])]
    # 1-D state: the piecewise-constant curve of the action means, two points per region
    curve = np.array(column(table(rrd, "/state/plot/policy"), "/state/plot/policy", "LineStrips2D:strips")[-1][0])
    assert curve.shape == (2 * final.n_regions, 2)
    order = np.argsort(low[:, 0])
    np.testing.assert_array_equal(curve[:, 1], np.repeat(result.policy.theta[order, 0], 2).astype(np.float32))


def test_expansions_appear_at_the_recorded_iterations(lqr1d):
    result, mcap, rrd = lqr1d
    recorded = [e.iteration for e in read_recording(mcap).events if type(e).__name__ == "SplitApplied"]
    assert recorded == result.split_iterations and recorded
    log = table(rrd, "/log")
    texts = [v[0] for v in column(log, "/log", "TextLog:text")]
    its = log.column("iteration").to_pylist()
    assert [it for it, text in zip(its, texts) if " split region " in text] == recorded
    assert any(text.startswith("run finished (iterations): 60 iterations") for text in texts)
    assert table(rrd, "/partition").column("iteration").to_pylist() == [0, *recorded]
    chosen = table(rrd, "/split_test/p_chosen").column("iteration").to_pylist()
    assert chosen == recorded


def test_split_search_candidates_and_angles(lqr1d):
    _, mcap, rrd = lqr1d
    searches = [e for e in read_recording(mcap).events if type(e).__name__ == "SplitSearched"]
    t = table(rrd, "/search/plot/candidates", index="search")
    assert t.column("search").to_pylist() == list(range(len(searches)))
    last = searches[-1].result
    valid = column(t, "/search/plot/candidates", "gaps.SplitCandidates:valid")[-1]
    assert valid == last.test.valid.tolist()
    pts = np.array(column(t, "/search/plot/candidates", "Points2D:positions")[-1])
    np.testing.assert_array_equal(pts[:, 0], last.thresholds.astype(np.float32))
    colors = column(t, "/search/plot/candidates", "Points2D:colors")[-1]
    assert len(set(c for c, v in zip(colors, valid) if v)) == 1  # one colour for every valid candidate
    angles = table(rrd, "/search/angles", index="search")
    bars = column(angles, "/search/angles", "BarChart:values")
    assert sum(bars[-1][0]["buffer"]) == np.isfinite(last.chosen_angles).sum()


def test_rerun_rrd_verify_accepts_the_files(lqr1d, lqr2d, tmp_path):
    sample = to_rerun(SAMPLE, tmp_path / "sample.rrd")
    for path in (lqr1d[2], lqr2d[2], sample):
        done = rrd_verify(path)
        assert done.returncode == 0, done.stderr[-2000:]


def test_live_and_to_rerun_hold_the_same_data(lqr1d, tmp_path):
    _, mcap, rrd = lqr1d
    converted = to_rerun(mcap, tmp_path / "converted.rrd", flush_seconds=None)
    assert rows(converted) == rows(rrd)
    # The order of chunks in the file depends on the SDK's batcher threads, hence --unordered.
    assert rc.RrdReader(converted).recordings()[0].recording_id == rc.RrdReader(rrd).recordings()[0].recording_id
    done = subprocess.run([rerun_cli(), "rrd", "compare", "--unordered", str(rrd), str(converted)], capture_output=True, text=True,
                          env=CLI_ENV, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]


def test_wall_clock_flushes_change_chunks_not_data(lqr1d, tmp_path):
    _, mcap, rrd = lqr1d
    converted = to_rerun(mcap, tmp_path / "timed.rrd", flush_seconds=0.0)  # a flush after every iteration
    assert rows(converted) == rows(rrd)


def test_to_rerun_on_the_committed_sample(tmp_path):
    out = to_rerun(SAMPLE, tmp_path / "sample.rrd")
    recording = read_recording(SAMPLE)
    t = table(out, "/metrics/J")
    assert [v[0] for v in column(t, "/metrics/J", "Scalars:scalars")] == [e.J for e in recording.iterations]
    with pytest.raises(RecordingExists):
        to_rerun(SAMPLE, out)
    # the run's versions come from the record, not from the converting process
    props = rc.RrdReader(out).store().stream().collect().reader(None, contents="/__properties/**").to_arrow_table()
    versions = {k.split(":")[-1]: v[0] for k, v in props.to_pylist()[0].items() if k.startswith("property:versions:gaps.Versions:")}
    assert versions["numpy"] == recording.metadata["gaps.versions"]["numpy"]


def test_two_dimensional_partition_boxes(lqr2d):
    result, mcap, rrd = lqr2d
    assert result.policy.n_regions > 1
    boxes = table(rrd, "/state/plot/regions")
    centers = np.array(column(boxes, "/state/plot/regions", "Boxes2D:centers")[-1])
    half = np.array(column(boxes, "/state/plot/regions", "Boxes2D:half_sizes")[-1])
    low, high = result.policy.partition.boxes()
    events = read_recording(mcap).iterations
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive].astype(np.float32) for e in events])
    lo, hi = clipped_boxes(low, high, visited.min(axis=0), visited.max(axis=0))
    np.testing.assert_allclose(centers - half, lo, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(centers + half, hi, rtol=1e-5, atol=1e-5)
    colors = column(boxes, "/state/plot/regions", "Boxes2D:colors")[-1]
    assert len(colors) == result.policy.n_regions
    strips = column(table(rrd, "/state/plot/trajectories"), "/state/plot/trajectories", "LineStrips2D:strips")[-1]
    assert len(strips) == 10 and all(len(s) == 11 for s in strips)  # H = 10 steps + the final state


def test_higher_dimensions_project_on_two_axes_with_finite_clipped_boxes(tmp_path):
    mcap, rrd = tmp_path / "r.mcap", tmp_path / "r.rrd"
    result = train(Config(env="lqr3d", algo="gaps", iterations=30, max_epoch_iterations=10, expansion_retries=5, seed=1),
                   Tee(McapRecorder(mcap), RerunRecorder(rrd, projection=(2, 0), trajectories=3, trajectory_points=4)))
    boxes = table(rrd, "/state/plot/regions")
    centers = np.array(column(boxes, "/state/plot/regions", "Boxes2D:centers")[-1])
    half = np.array(column(boxes, "/state/plot/regions", "Boxes2D:half_sizes")[-1])
    assert centers.shape == (result.policy.n_regions, 2) and np.isfinite(centers).all() and np.isfinite(half).all()
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive][:, [2, 0]] for e in read_recording(mcap).iterations])
    assert (centers - half >= visited.min(axis=0) - 1e-5).all() and (centers + half <= visited.max(axis=0) + 1e-5).all()
    strips = column(table(rrd, "/state/plot/trajectories"), "/state/plot/trajectories", "LineStrips2D:strips")[-1]
    assert len(strips) == 3 and all(len(s) == 5 for s in strips)  # stride 3 over 11 states, last state kept


def test_gpomdp_linear_policy(tmp_path):
    rrd = tmp_path / "g.rrd"
    result = train(Config(env="lqr1d", algo="gpomdp", iterations=5), RerunRecorder(rrd))
    t = table(rrd, "/metrics/J")
    assert [v[0] for v in column(t, "/metrics/J", "Scalars:scalars")] == list(result.J)
    curve = np.array(column(table(rrd, "/state/plot/policy"), "/state/plot/policy", "LineStrips2D:strips")[-1][0])
    np.testing.assert_allclose(curve[:, 1], result.policy.K[0, 0] * curve[:, 0], rtol=1e-5)
    assert rrd_verify(rrd).returncode == 0


def test_refuses_to_overwrite_and_default_path(tmp_path):
    path = tmp_path / "x.rrd"
    path.write_bytes(b"")
    with pytest.raises(RecordingExists):
        RerunRecorder(path)
    RerunRecorder(path, force=True).close()  # never started: nothing written
    assert rerun_path_for("recordings/a-b.mcap") == Path("recordings/a-b.rrd")


def test_blueprint_is_in_the_file(lqr1d):
    reader = rc.RrdReader(lqr1d[2])
    assert len(reader.blueprints()) == 1
    entities = {c.entity_path for c in reader.stream(store=reader.blueprints()[0])}
    assert "/time_panel" in entities and sum(e.startswith("/view/") and e.count("/") == 2 for e in entities) >= 8


def test_view_resolves_runs_and_needs_a_display(lqr1d, tmp_path, monkeypatch, capsys):
    _, mcap, rrd = lqr1d
    assert resolve_rrd(mcap) == rrd and resolve_rrd(rrd) == rrd
    assert resolve_rrd(mcap.with_suffix("")) == rrd
    converted = resolve_rrd(SAMPLE, tmp_path)  # no .rrd next to the sample: converted into the scratch folder
    assert converted.parent == tmp_path and converted.is_file()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert view(rrd) == 2
    assert "--web" in capsys.readouterr().err
    assert view(tmp_path / "missing.mcap", web=True) == 2


def test_view_web_serves_the_viewer_on_localhost(lqr1d):
    rrd = lqr1d[2]
    wp, gp = _free_port(0), _free_port(0)
    assert web_url(wp, gp) == f"http://127.0.0.1:{wp}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{gp}%2Fproxy"
    process = subprocess.Popen(web_command(rrd, wp, gp), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=CLI_ENV)
    try:
        deadline, page = time.monotonic() + 30, ""
        while time.monotonic() < deadline and not page:
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{wp}/", timeout=2).read().decode()
            except OSError:
                time.sleep(0.2)
        assert "Rerun" in page
    finally:
        process.terminate()
        process.wait(timeout=10)
