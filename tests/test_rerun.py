"""The Rerun view (recorders.rerun_recorder, recorders.rerun_view): read the .rrd back and check it
against the MCAP record and the final policy; live and converted files hold the same data."""

from __future__ import annotations

import math
import sys
import os
import subprocess
import time
import urllib.error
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
from gaps.envs import make_env
from gaps.lqr_exact import best_linear_policy
from recorders.rerun_recorder import RecordingExists, RerunRecorder, clipped_boxes, rerun_path_for
from recorders.rerun_rrd import Canvas, nice_ticks, read_frame, tick_label, write_frame
from recorders.rerun_view import (_free_port, data_url, resolve_rrd, rerun_cli, serve_rrd, to_rerun, view, web_command,
                                  web_url)

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
COMMAND = ["gaps", "train", "--test"]
CLI_ENV = {**os.environ, "CI": "1"}


def run(folder: Path, name: str, background: bool = True, **config):
    """A small run written to NAME.mcap and NAME.rrd through one Tee, as `gaps train` does (the .rrd by a child process)."""
    mcap, rrd = folder / f"{name}.mcap", folder / f"{name}.rrd"
    record = McapRecorder(mcap, command_line=COMMAND)
    result = train(Config(seed=0, **config), Tee(record, RerunRecorder(rrd, command_line=COMMAND, flush_seconds=None,
                                                                       background=background,
                                                                       record_identity=lambda: record.identity)))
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
    drawn = table(rrd, "/policy/values")
    assert drawn.column("iteration").to_pylist()[-1] == 59
    events = read_recording(mcap).iterations
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive] for e in events])
    lo, hi = clipped_boxes(low, high, visited.min(axis=0), visited.max(axis=0))
    order = np.argsort(lo[:, 0], kind="stable")
    np.testing.assert_array_equal(column(drawn, "/policy/values", "gaps.RegionsDrawn:region")[-1], order)
    np.testing.assert_array_equal(column(drawn, "/policy/values", "gaps.RegionsDrawn:low")[-1], lo[order, 0])
    np.testing.assert_array_equal(column(drawn, "/policy/values", "gaps.RegionsDrawn:high")[-1], hi[order, 0])
    np.testing.assert_array_equal(column(drawn, "/policy/values", "gaps.RegionsDrawn:value")[-1],
                                  result.policy.theta[order, 0])
    # 1-D state: the piecewise-constant curve of the action means (two points per region), on a canvas whose
    # y-range is fitted to the curve: its lowest and highest points sit inside the frame, near its edges.
    curve = np.array(column(table(rrd, "/policy/curve"), "/policy/curve", "LineStrips2D:strips")[-1][0])
    assert curve.shape == (2 * final.n_regions, 2)
    theta = np.repeat(result.policy.theta[order, 0], 2)
    xs, ys = curve[:, 0], curve[:, 1]
    assert xs[0] == 0 and abs(xs[-1] - 1.6) < 1e-6 and (np.diff(xs) >= 0).all()  # state on x, across the canvas
    assert 0 < ys.min() < 0.2 and 0.8 < ys.max() < 1.0  # fitted: the extreme means sit near the frame's edges
    # y grows downwards: the canvas y is a decreasing affine map of the mean
    np.testing.assert_allclose(ys, ys[0] + (theta - theta[0]) * (ys.max() - ys.min()) / -(theta.max() - theta.min()),
                               atol=1e-5)


def test_step_series_hold_their_changes_and_read_exactly_at_every_iteration(lqr1d):
    """size/regions is drawn with a point where it changes, the one before it and the last: at any
    iteration, the latest point at or before it is the recorded value."""
    result, mcap, rrd = lqr1d
    t = table(rrd, "/size/regions")
    its = t.column("iteration").to_pylist()
    values = [v[0] for v in column(t, "/size/regions", "Scalars:scalars")]
    recorded = [e.n_regions_after for e in read_recording(mcap).iterations]
    assert len(its) < len(recorded) and its[0] == 0 and its[-1] == len(recorded) - 1
    at = np.searchsorted(its, np.arange(len(recorded)), side="right") - 1
    assert [values[i] for i in at] == recorded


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
    t = table(rrd, "/search/values", index="search")
    assert t.column("search").to_pylist() == list(range(len(searches)))
    last = searches[-1].result
    valid = column(t, "/search/values", "gaps.SplitCandidates:valid")[-1]
    assert valid == last.test.valid.tolist()
    assert column(t, "/search/values", "gaps.SplitCandidates:threshold")[-1] == last.thresholds.tolist()
    pts = np.array(column(table(rrd, "/search/candidates", index="search"), "/search/candidates", "Points2D:positions")[-1])
    # x: the thresholds in the search canvas's order; y: valid and tested candidates above the strip of untested ones
    assert np.array_equal(np.argsort(pts[:, 0], kind="stable"), np.argsort(last.thresholds.astype(np.float32), kind="stable"))
    tested = last.test.n_angles >= searches[-1].settings.min_angles
    if tested.any() and (~tested).any():
        assert pts[tested, 1].max() < pts[~tested, 1].min()  # (y grows downwards)
    colors = column(table(rrd, "/search/candidates", index="search"), "/search/candidates", "Points2D:colors")[-1]
    assert len(set(c for c, v in zip(colors, valid) if v)) <= 1  # one colour for every valid candidate
    title = column(table(rrd, "/search/title", index="search"), "/search/title", "Points2D:labels")[-1]
    assert title[0].startswith(f"search {len(searches) - 1}, iteration {searches[-1].iteration}, region {last.region}:")
    hist = table(rrd, "/search_angles/counts", index="search")
    counts = column(hist, "/search_angles/counts", "gaps.AngleHistogram:counts")[-1]
    expected = last.chosen_angles if last.found else last.test.mean_angle[tested]
    assert counts == np.histogram(expected[np.isfinite(expected)], bins=18, range=(0, math.pi))[0].tolist()
    outline = column(table(rrd, "/search_angles/histogram", index="search"), "/search_angles/histogram",
                     "LineStrips2D:strips")[-1][0]
    assert len(outline) == 2 * 18 + 2  # a step outline of the 18 bins, closed on the axis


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
    drawn = table(rrd, "/state/values")
    low, high = result.policy.partition.boxes()
    events = read_recording(mcap).iterations
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive] for e in events])
    lo, hi = clipped_boxes(low, high, visited.min(axis=0), visited.max(axis=0))
    m = result.policy.n_regions
    np.testing.assert_array_equal(np.reshape(column(drawn, "/state/values", "gaps.RegionsDrawn:low")[-1], (m, 2)), lo)
    np.testing.assert_array_equal(np.reshape(column(drawn, "/state/values", "gaps.RegionsDrawn:high")[-1], (m, 2)), hi)
    # the fill colour is by the action norm by default (dA = 2)
    np.testing.assert_allclose(column(drawn, "/state/values", "gaps.RegionsDrawn:value")[-1],
                               np.linalg.norm(result.policy.theta, axis=1))
    # the fill image holds region m + 1 where the canvas shows region m: check at each box's centre
    fill = table(rrd, "/state/fill")
    image = column(fill, "/state/fill", "SegmentationImage:buffer")[-1][0]
    fmt = column(fill, "/state/fill", "SegmentationImage:format")[-1][0]
    ids = np.frombuffer(bytes(image), np.uint8).reshape(fmt["height"], fmt["width"])
    canvas = Canvas((lo[:, 0].min(), hi[:, 0].max()), (lo[:, 1].min(), hi[:, 1].max()))
    centre = (lo + hi) / 2
    cols = np.clip((canvas.cx(centre[:, 0]) / 1.6 * fmt["width"]).astype(int), 0, fmt["width"] - 1)
    rows = np.clip((canvas.cy(centre[:, 1]) * fmt["height"]).astype(int), 0, fmt["height"] - 1)
    wide = (hi - lo)[:, 0] > 4 * (hi[:, 0].max() - lo[:, 0].min()) / fmt["width"]
    tall = (hi - lo)[:, 1] > 4 * (hi[:, 1].max() - lo[:, 1].min()) / fmt["height"]
    big = wide & tall
    assert big.any()
    np.testing.assert_array_equal(ids[rows[big], cols[big]], np.arange(m)[big] + 1)
    strips = column(table(rrd, "/trajectories/states"), "/trajectories/states", "LineStrips2D:strips")[-1]
    assert len(strips) == 10 and all(len(s) == 11 for s in strips)  # H = 10 steps + the final state


def test_higher_dimensions_project_on_two_axes_with_finite_clipped_boxes(tmp_path):
    mcap, rrd = tmp_path / "r.mcap", tmp_path / "r.rrd"
    result = train(Config(env="lqr3d", algo="gaps", iterations=30, max_epoch_iterations=10, expansion_retries=5, seed=1),
                   Tee(McapRecorder(mcap), RerunRecorder(rrd, projection=(2, 0), trajectories=3, trajectory_points=4)))
    m = result.policy.n_regions
    drawn = table(rrd, "/state/values")
    low = np.reshape(column(drawn, "/state/values", "gaps.RegionsDrawn:low")[-1], (m, 2))
    high = np.reshape(column(drawn, "/state/values", "gaps.RegionsDrawn:high")[-1], (m, 2))
    assert np.isfinite(low).all() and np.isfinite(high).all()
    visited = np.concatenate([e.batch.states[:, :-1][e.batch.alive][:, [2, 0]] for e in read_recording(mcap).iterations])
    assert (low >= visited.min(axis=0)).all() and (high <= visited.max(axis=0)).all()
    boxes = table(rrd, "/state/regions")
    centers = np.array(column(boxes, "/state/regions", "Boxes2D:centers")[-1])
    half = np.array(column(boxes, "/state/regions", "Boxes2D:half_sizes")[-1])
    assert centers.shape == (m, 2) and (centers - half >= -1e-5).all() and (centers + half <= [1.6 + 1e-5, 1 + 1e-5]).all()
    strips = column(table(rrd, "/trajectories/states"), "/trajectories/states", "LineStrips2D:strips")[-1]
    assert len(strips) == 3 and all(len(s) == 5 for s in strips)  # stride 3 over 11 states, last state kept


def test_gpomdp_linear_policy_and_the_exact_optimum(tmp_path):
    rrd = tmp_path / "g.rrd"
    result = train(Config(env="lqr1d", algo="gpomdp", iterations=5), RerunRecorder(rrd))
    t = table(rrd, "/metrics/J")
    assert [v[0] for v in column(t, "/metrics/J", "Scalars:scalars")] == list(result.J)
    # a = K s: a straight line through the canvas, falling when K < 0 (y grows downwards)
    curve = np.array(column(table(rrd, "/policy/curve"), "/policy/curve", "LineStrips2D:strips")[-1][0])
    assert curve.shape == (2, 2) and (curve[1, 1] > curve[0, 1]) == (result.policy.K[0, 0] < 0)
    # J* of the best linear policy, exactly, on every iteration; the band is J +- 2 standard errors
    c = result.config
    j_star = best_linear_policy(make_env("lqr1d"), c.sigma, c.horizon, c.gamma)[1]
    star = table(rrd, "/metrics/J_star")  # a constant: drawn from the first to the last iteration
    assert [v[0] for v in column(star, "/metrics/J_star", "Scalars:scalars")] == [j_star] * 2
    assert star.column("iteration").to_pylist() == [0, 4]
    se = [v[0] for v in column(table(rrd, "/metrics/J_stderr"), "/metrics/J_stderr", "Scalars:scalars")]
    upper = [v[0] for v in column(table(rrd, "/metrics/J_band/upper"), "/metrics/J_band/upper", "Scalars:scalars")]
    np.testing.assert_allclose(upper, result.J + 2 * np.array(se))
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
    assert "/time_panel" in entities and sum(e.startswith("/view/") and e.count("/") == 2 for e in entities) >= 11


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


def test_view_web_serves_the_viewer_and_the_file_on_localhost(lqr1d):
    rrd = lqr1d[2]
    wp, dp = _free_port(0), _free_port(0)
    data = data_url(rrd, dp)
    assert data == f"http://127.0.0.1:{dp}/lqr1d.rrd"
    assert web_url(wp, data) == f"http://127.0.0.1:{wp}/?url=http%3A%2F%2F127.0.0.1%3A{dp}%2Flqr1d.rrd"
    server = serve_rrd(rrd, dp)
    process = subprocess.Popen(web_command(wp, data), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=CLI_ENV)
    try:
        # the file, byte for byte, with the header the viewer page needs; nothing else is served
        with urllib.request.urlopen(data, timeout=10) as r:
            assert r.read() == rrd.read_bytes() and r.headers["Access-Control-Allow-Origin"] == "*"
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"http://127.0.0.1:{dp}/other.rrd", timeout=10)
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
        server.shutdown()
        server.server_close()


def test_frames_round_trip_numbers_only():
    import io

    buffer = io.BytesIO()
    write_frame(buffer, "draw", {"iteration": 3, "J": "nan", "lo": np.array([1.5, -2.0]), "ok": np.array([True, False]),
                                 "ids": np.arange(6, dtype=np.int32).reshape(2, 3)})
    buffer.seek(0)
    kind, f = read_frame(buffer)
    assert kind == "draw" and f["iteration"] == 3 and math.isnan(float(f["J"]))
    np.testing.assert_array_equal(f["lo"], [1.5, -2.0])
    assert f["ids"].shape == (2, 3) and f["ids"].dtype == np.int32 and f["ok"].tolist() == [True, False]
    assert read_frame(buffer) is None  # the end of the stream
    buffer = io.BytesIO()
    write_frame(buffer, "x", {"a": np.array(["text"])})  # only numbers and booleans travel as arrays
    buffer.seek(0)
    with pytest.raises(ValueError):
        read_frame(buffer)


def test_ticks_are_round_and_inside_the_range():
    ticks, step = nice_ticks(-5.3, 5.25)
    assert step == 2 and ticks.tolist() == [-4.0, -2.0, 0.0, 2.0, 4.0]
    assert [tick_label(v, step) for v in ticks] == ["-4", "-2", "0", "2", "4"]
    ticks, step = nice_ticks(-5.3, 5.25, 4)
    assert step == 2.5 and [tick_label(v, step) for v in ticks] == ["-5.0", "-2.5", "0", "2.5", "5.0"]
    ticks, step = nice_ticks(0.0412, 0.0538)
    assert step == 0.0025 and ticks[0] >= 0.0412 and ticks[-1] <= 0.0538 and len(ticks) == 5
    assert tick_label(0.045, step) == "0.0450" and tick_label(0.0475, step) == "0.0475"
    c = Canvas((-2.0, 2.0), (0.0, 1.0))
    np.testing.assert_allclose(c.xy(np.array([[-2.0, 1.0], [2.0, 0.0]])), [[0.0, 0.0], [1.6, 1.0]])


def test_config_strings_are_not_quoted(lqr1d):
    props = rc.RrdReader(lqr1d[2]).store().stream().collect().reader(None, contents="/__properties/**").to_arrow_table()
    row = props.to_pylist()[0]
    config = {k.split(":")[-1]: v for k, v in row.items() if k.startswith("property:config:gaps.Config:")}
    assert config["env"][0] == "lqr1d" and config["algo"][0] == "gaps" and config["iterations"][0] == "60"
    assert config["max_splits"][0] == "null"


def test_background_writer_and_in_process_writer_hold_the_same_data(lqr1d, tmp_path):
    _, mcap, rrd = lqr1d  # written by the child process
    converted = to_rerun(mcap, tmp_path / "in-process.rrd", flush_seconds=None)
    assert rows(converted) == rows(rrd)


def test_a_failing_background_writer_does_not_stop_training(tmp_path, monkeypatch):
    import recorders.rerun_recorder as module

    def broken():
        return module._Child(subprocess.Popen([sys.executable, "-c", "import sys; print('no rerun here', file=sys.stderr); sys.exit(3)"],
                                              stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))

    monkeypatch.setattr(module, "_start_writer", broken)
    recorder = RerunRecorder(tmp_path / "x.rrd", metadata={}, background=True)
    result = train(Config(env="lqr1d", algo="gaps", iterations=30, seed=0), recorder)
    recorder.close()
    assert len(result.J) == 30 and "no rerun here" in recorder.error


def test_color_by_an_action_component(lqr2d, tmp_path):
    result, mcap, _ = lqr2d
    out = to_rerun(mcap, tmp_path / "c1.rrd", color_by=1)
    drawn = table(out, "/state/values")
    np.testing.assert_allclose(column(drawn, "/state/values", "gaps.RegionsDrawn:value")[-1], result.policy.theta[:, 1])
    labels = column(table(out, "/state/legend/labels"), "/state/legend/labels", "Points2D:labels")[-1]
    assert labels[-1] == "mean action[1]" and "0" in labels  # a signed scale, symmetric around 0
