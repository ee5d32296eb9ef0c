"""recorders.rerun_native builds Rerun components without the SDK's archetype classes: they must be
exactly the components those classes build (descriptors, arrow types, values), and its blueprint the
blueprint `rerun.blueprint` logs. This test imports the SDK (the writer never does) and compares."""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

os.environ.setdefault("CI", "1")

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk as rc

from recorders import rerun_native as rn

rn.load()


def sdk_row(archetype) -> dict:
    """{(component, archetype, component type): arrow array} of an SDK archetype logged as one row."""
    return {(b.component_descriptor().component, b.component_descriptor().archetype,
             b.component_descriptor().component_type): b.as_arrow_array() for b in archetype.as_component_batches()}


def sdk_columns(columns) -> dict:
    return {(c.component_descriptor().component, c.component_descriptor().archetype,
             c.component_descriptor().component_type): c.as_arrow_array() for c in columns}


def ours(components: dict) -> dict:
    return {(d.component, d.archetype, d.component_type): a for d, a in components.items()}


def same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        assert a[key].type == b[key].type, key
        assert a[key].to_pylist() == b[key].to_pylist(), key


RGBA = np.array([[10, 20, 30, 255], [200, 100, 0, 128]], np.uint8)


def test_one_row_archetypes_equal_the_sdks():
    same(ours(rn.series_lines("J", RGBA[0], 1.5)), sdk_row(rr.SeriesLines(names="J", colors=[RGBA[0]], widths=1.5)))
    same(ours(rn.series_lines("J", RGBA[0], 1.5, "Off")),
         sdk_row(rr.SeriesLines(names="J", colors=[RGBA[0]], widths=1.5, aggregation_policy="Off")))
    same(ours(rn.series_points("p", RGBA[1], 4.5)), sdk_row(rr.SeriesPoints(names="p", colors=[RGBA[1]], marker_sizes=4.5)))
    same(ours(rn.text_log("hello", "WARN")), sdk_row(rr.TextLog("hello", level="WARN")))
    same(ours(rn.text_document("# x", "text/markdown")), sdk_row(rr.TextDocument("# x", media_type="text/markdown")))
    same(ours(rn.transform(scale=[0.5, 2.0, 1.0], translation=[1.0, 0.0, 0.0])),
         sdk_row(rr.Transform3D(scale=[0.5, 2.0, 1.0], translation=[1.0, 0.0, 0.0])))
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    same(ours(rn.image(rgb, "RGB")), sdk_row(rr.Image(rgb, color_model="RGB")))
    lut = np.arange(4 * 1 * 4, dtype=np.uint8).reshape(4, 1, 4)
    same(ours(rn.image(lut, "RGBA")), sdk_row(rr.Image(lut, color_model="RGBA")))
    for dtype in (np.uint8, np.uint16):
        ids = np.arange(6, dtype=dtype).reshape(2, 3)
        same(ours(rn.segmentation_image(ids, 1.0)), sdk_row(rr.SegmentationImage(ids, opacity=1.0)))
    classes = [(1, "r0", (1, 2, 3, 255)), (2, "r1", (9, 8, 7, 255))]
    same(ours(rn.annotation_context(classes)), sdk_row(rr.AnnotationContext(classes)))
    strip = np.array([[0.0, 0.5], [1.6, 0.5]], np.float32)
    same(ours(rn.line_strips([strip], [RGBA[0]], -1.0)), sdk_row(rr.LineStrips2D([strip], colors=[RGBA[0]], radii=-1.0)))


def test_columns_equal_the_sdks():
    values = np.array([1.0, -2.5, 3.0])
    same(ours(rn.scalars_column(values)), sdk_columns(rr.Scalars.columns(scalars=values)))
    points = np.arange(10, dtype=np.float32).reshape(5, 2)
    lengths, per_row = np.array([2, 3]), [1, 1]
    strips = [points[:2], points[2:]]
    same(ours(rn.strips_column(points, lengths, per_row, RGBA, -1.0)),
         sdk_columns(rr.LineStrips2D.columns(strips=strips, colors=RGBA, radii=np.full(2, -1.0, np.float32)).partition(per_row)))
    colours = np.tile(RGBA[:1], (5, 1))
    radii = np.linspace(0, 1, 5).astype(np.float32)
    labels = list("abcde")
    same(ours(rn.points_column(points, [2, 3], colours, radii, labels)),
         sdk_columns(rr.Points2D.columns(positions=points, colors=colours, radii=radii, labels=labels).partition([2, 3])))
    same(ours(rn.points_column(points, [2, 3], colours, radii)),
         sdk_columns(rr.Points2D.columns(positions=points, colors=colours, radii=radii).partition([2, 3])))
    half = points + 1
    same(ours(rn.boxes_column(points, half, [4, 1], colours, labels, -1.0)),
         sdk_columns(rr.Boxes2D.columns(centers=points, half_sizes=half, colors=colours, labels=labels,
                                        radii=np.full(5, -1.0, np.float32)).partition([4, 1])))


def test_gaps_values_keep_nan_as_null_and_shapes():
    row = ours(rn.values("gaps.X", a=np.array([1.0, np.nan]), b=np.arange(6).reshape(3, 2), s="text", n=3, f=0.5))
    assert row[("gaps.X:a", "gaps.X", None)].to_pylist() == [1.0, None]
    assert row[("gaps.X:b", "gaps.X", None)].to_pylist() == [[0, 1], [2, 3], [4, 5]]
    assert row[("gaps.X:s", "gaps.X", None)].to_pylist() == ["text"] and row[("gaps.X:n", "gaps.X", None)].type == pa.int64()
    column = ours(rn.values_column("gaps.X", [1, 2], a=np.array([1.0, 2.0, np.nan])))
    assert column[("gaps.X:a", "gaps.X", None)].to_pylist() == [[1.0], [2.0, None]]


# -- the blueprint ---------------------------------------------------------------------------------

def to_sdk(item):
    """The same layout through rerun.blueprint."""
    if isinstance(item, rn.View):
        kw = dict(origin=item.origin, name=item.name, contents=item.contents)
        if item.kind == "TimeSeries":
            return rrb.TimeSeriesView(**kw, plot_legend=rrb.PlotLegend(visible=item.legend),
                                      **({"axis_y": rrb.ScalarAxis(range=item.y_range)} if item.y_range else {}))
        if item.kind == "2D":
            (x0, x1), (y0, y1) = item.bounds
            return rrb.Spatial2DView(**kw, visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1]))
        return {"TextLog": rrb.TextLogView, "TextDocument": rrb.TextDocumentView}[item.kind](**kw)
    children = [to_sdk(c) for c in item.items]
    if item.kind == "Horizontal":
        return rrb.Horizontal(*children, column_shares=item.shares)
    return rrb.Vertical(*children, row_shares=item.shares)


def blueprint_rows(data: bytes) -> list:
    """The blueprint store's rows, ids replaced by what they name (a view by its name, a container by its contents)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "b.rrd"
        path.write_bytes(data)
        reader = rc.RrdReader(path)
        rows = []
        for chunk in reader.stream(store=reader.blueprints()[0]):
            for r in chunk.to_record_batch().to_pylist():
                rows.append((chunk.entity_path, {k: v for k, v in r.items() if ":" in k}))
    uid = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")
    names = {}
    for entity, r in rows:
        if "ViewBlueprint:display_name" in r:
            names[uid.search(entity).group()] = r["ViewBlueprint:display_name"][0]
    for _ in range(5):  # containers, innermost first
        for entity, r in rows:
            if "ContainerBlueprint:contents" in r:
                names[uid.search(entity).group()] = "[" + ",".join(
                    names.get(uid.search(c).group(), "?") for c in r["ContainerBlueprint:contents"]) + "]"
    by_bytes = {str(list(__import__("uuid").UUID(k).bytes)): v for k, v in names.items()}

    def canon(x):
        text = repr(x)
        text = uid.sub(lambda m: names.get(m.group(), "?"), text)
        for b, name in by_bytes.items():
            text = text.replace(b, name)
        return text

    return sorted(canon((e, sorted(r.items()))) for e, r in rows)


def test_the_blueprint_equals_the_one_rerun_blueprint_logs(tmp_path):
    views = rn.Container("Vertical", [
        rn.View("TimeSeries", "metrics", "Return J", contents=["metrics/J", "metrics/J_band/**"], legend=False),
        rn.View("TimeSeries", "metrics/step_size", "Step size", legend=False, y_range=(0.0, 0.0012))], [1.0, 2.0])
    middle = rn.Container("Vertical", [rn.View("2D", "policy", "Policy now", bounds=((-0.24, 1.65), (-0.1, 1.17)))])
    right = rn.Container("Vertical", [rn.View("TextLog", "log", "Log"), rn.View("TextDocument", "run", "Run")])
    ours_bp = rn.Blueprint(rn.Container("Horizontal", [views, middle, right], [1.2, 1.45, 1.15]), timeline="iteration")

    stream = rn.Stream("gaps test", "r1", rows_per_chunk=1)
    stream.to_memory()
    stream.send_blueprint(ours_bp, make_active=True)
    stream.disconnect()
    mine = stream.read()

    rec = rr.RecordingStream("gaps test", recording_id="r2")
    binary = rec.binary_stream()
    rec.send_blueprint(rrb.Blueprint(to_sdk(ours_bp.root), rrb.TimePanel(timeline="iteration", play_state="following",
                                                                          state="collapsed"),
                                     rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed")),
                       make_active=True, make_default=True)
    rec.disconnect()
    theirs = binary.read(flush=True)
    assert blueprint_rows(mine) == blueprint_rows(theirs)
    assert any("Return J" in row for row in blueprint_rows(mine))


def test_the_writer_never_imports_the_sdk_classes(tmp_path):
    import subprocess
    import sys

    code = ("import sys; from gaps import Config, train; from recorders.rerun_recorder import RerunRecorder; "
            f"train(Config(env='lqr1d', algo='gaps', iterations=12, seed=0), RerunRecorder({str(tmp_path / 'x.rrd')!r}, "
            "metadata={})); print('rerun' in sys.modules, 'rerun_bindings' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["False", "True"] and (tmp_path / "x.rrd").stat().st_size > 10_000
