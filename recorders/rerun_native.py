"""The Rerun data the view writes, built as arrow arrays and sent through the SDK's native core.

Why not the SDK's archetype classes (`import rerun`): importing them costs about 0.25 s of CPU
(hundreds of generated modules) in every process that writes a view, a fifth of a whole
1000-iteration lqr1d run, while the native core (`rerun_bindings`, the same Rust code the
classes call) and pyarrow load in about 0.04 s. So this module builds, for the few archetypes
the view uses, exactly the components those classes build (the same descriptors and arrow
types, checked against the SDK's own classes in tests/test_rerun_native.py) and hands them to
`rerun_bindings.log_arrow_msg` / `send_arrow_chunk`, as `rerun.log` / `rerun.send_columns` do.
The blueprint is data too: `rerun.blueprint` logs views, containers and panels as components of
a blueprint store, and `Blueprint` here logs the same components (view and container ids are
UUID-5s of their place in the layout, so a blueprint is a function of its description).

Pinned to rerun-sdk 0.41 (constraints.txt). Nothing here is imported at module level but numpy:
`load()` imports pyarrow and rerun_bindings, in the process that writes.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field

import numpy as np

pa = None  # pyarrow, after load()
bindings = None  # rerun_bindings, after load()


def load() -> None:
    """Import pyarrow and the SDK's native core (once)."""
    global pa, bindings
    if bindings is None:
        import pyarrow  # noqa: PLC0415 - only a writer needs it
        import rerun_bindings  # noqa: PLC0415

        pa, bindings = pyarrow, rerun_bindings
        _types()


class T:
    """Arrow types of the components (filled by load())."""


def _types() -> None:
    def fixed(value, n):
        return pa.list_(pa.field("item", value, nullable=False), n)

    T.vec2 = fixed(pa.float32(), 2)
    T.vec3 = fixed(pa.float32(), 3)
    T.range1 = fixed(pa.float64(), 2)
    T.uuid = fixed(pa.uint8(), 16)
    T.strip = pa.list_(pa.field("item", T.vec2, nullable=False))
    T.buffer = pa.list_(pa.field("item", pa.uint8(), nullable=False))
    T.image_format = pa.struct([pa.field("width", pa.uint32(), nullable=False),
                                pa.field("height", pa.uint32(), nullable=False), pa.field("pixel_format", pa.uint8()),
                                pa.field("color_model", pa.uint8()), pa.field("channel_datatype", pa.uint8())])
    info = pa.struct([pa.field("id", pa.uint16(), nullable=False), pa.field("label", pa.utf8()),
                      pa.field("color", pa.uint32())])
    connection = pa.struct([pa.field("keypoint0", pa.uint16(), nullable=False),
                            pa.field("keypoint1", pa.uint16(), nullable=False)])
    description = pa.struct([pa.field("info", info, nullable=False),
                             pa.field("keypoint_annotations", pa.list_(pa.field("item", info, nullable=False)),
                                      nullable=False),
                             pa.field("keypoint_connections", pa.list_(pa.field("item", connection, nullable=False)),
                                      nullable=False)])
    T.annotation_class = pa.struct([pa.field("class_id", pa.uint16(), nullable=False),
                                    pa.field("class_description", description, nullable=False)])
    T.annotation_context = pa.list_(pa.field("item", T.annotation_class, nullable=False))
    T.visual_bounds = pa.struct([pa.field("x_range", T.range1, nullable=False),
                                 pa.field("y_range", T.range1, nullable=False)])


# -- descriptors ----------------------------------------------------------------------------------

_DESCRIPTORS: dict[tuple, object] = {}


def descriptor(archetype: str, name: str, component_type: str | None = None, *, blueprint: bool = False):
    """The descriptor of `archetype`'s field `name` (`Points2D`, `positions`, `Position2D`): as the SDK writes it."""
    key = (archetype, name, component_type, blueprint)
    d = _DESCRIPTORS.get(key)
    if d is None:
        if component_type is None:  # a gaps archetype: "gaps.X:name", no component type
            d = bindings.ComponentDescriptor(f"{archetype}:{name}", archetype=archetype)
        else:
            where = "rerun.blueprint" if blueprint else "rerun"
            own = component_type in BLUEPRINT_COMPONENTS
            d = bindings.ComponentDescriptor(
                f"{archetype}:{name}", archetype=f"{where}.archetypes.{archetype}",
                component_type=f"{'rerun.blueprint' if own else 'rerun'}.components.{component_type}")
        _DESCRIPTORS[key] = d
    return d


BLUEPRINT_COMPONENTS = {"PanelState", "ColumnShare", "RowShare", "ContainerKind", "IncludedContent", "ViewClass",
                        "ViewOrigin", "QueryExpression", "VisualBounds2D", "RootContainer", "TimelineName", "PlayState"}


# -- values -----------------------------------------------------------------------------------------

def rgba(colours) -> np.ndarray:
    """(n, 4) uint8 RGBA (or one colour) -> packed 0xRRGGBBAA uint32, as Rerun's Color."""
    c = np.asarray(colours, np.uint8).reshape(-1, 4).astype(np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | c[:, 3]


def _u32(values):
    return pa.array(np.ascontiguousarray(values, np.uint32), type=pa.uint32())


def _f32(values):
    return pa.array(np.ascontiguousarray(values, np.float32).ravel(), type=pa.float32())


def _vec(points, kind) -> object:
    flat = pa.array(np.ascontiguousarray(points, np.float32).ravel(), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, type=kind)


def _utf8(texts) -> object:
    return pa.array(list(texts), type=pa.utf8())


def _strips(points, lengths):
    """A LineStrip2D array: strips of `lengths` points taken in order from `points` (P, 2)."""
    offsets = np.zeros(len(lengths) + 1, np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), _vec(points, T.vec2), type=T.strip)


def _rows(values, lengths):
    """A column: `values` split into consecutive rows of `lengths` instances (list arrays, as `partition`)."""
    offsets = np.zeros(len(lengths) + 1, np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), values)


def nan_null(x):
    """float64 with NaN as null (`rerun rrd compare` counts NaN != NaN; null == null)."""
    x = np.asarray(x, dtype=np.float64)
    nan = np.isnan(x)
    return pa.array(np.where(nan, 0.0, x), type=pa.float64(), mask=nan if nan.any() else None)


def value_array(v):
    """A gaps-archetype value: arrays (float64 NaN as null; (n, k) as n fixed-size lists of k), text, numbers."""
    if isinstance(v, str):
        return _utf8([v])
    if isinstance(v, (bool, int, np.integer)):
        return pa.array([int(v)], type=pa.int64())
    if isinstance(v, (float, np.floating)):
        return pa.array([float(v)], type=pa.float64())
    if isinstance(v, (list, tuple)):
        v = np.asarray(v)
    if not isinstance(v, np.ndarray):
        return v  # already an arrow array
    flat = nan_null(v.ravel()) if v.dtype.kind == "f" else pa.array(v.ravel())
    return pa.FixedSizeListArray.from_arrays(flat, v.shape[1]) if v.ndim == 2 else flat


# -- archetypes: one row (log) ---------------------------------------------------------------------

def values(archetype: str, **components) -> dict:
    """Named values under a gaps archetype (their types never collide with another archetype's same names)."""
    return {descriptor(archetype, k): value_array(v) for k, v in components.items() if v is not None}


_AGGREGATION = {"Off": 1, "Average": 2, "Max": 3, "Min": 4, "MinMax": 5, "MinMaxAverage": 6}


def series_lines(name: str, colour, width: float, aggregation: str | None = None) -> dict:
    """A line series' style; `aggregation`: how the plot merges points that fall on one pixel column
    (Rerun's default averages them; "Off" keeps a step's two points, so the line steps)."""
    out = {descriptor("SeriesLines", "colors", "Color"): _u32(rgba(colour)),
           descriptor("SeriesLines", "names", "Name"): _utf8([name]),
           descriptor("SeriesLines", "widths", "StrokeWidth"): _f32([width])}
    if aggregation is not None:
        out[descriptor("SeriesLines", "aggregation_policy", "AggregationPolicy")] = pa.array(
            [_AGGREGATION[aggregation]], type=pa.uint8())
    return out


def series_points(name: str, colour, size: float) -> dict:
    return {descriptor("SeriesPoints", "colors", "Color"): _u32(rgba(colour)),
            descriptor("SeriesPoints", "marker_sizes", "MarkerSize"): _f32([size]),
            descriptor("SeriesPoints", "names", "Name"): _utf8([name])}


def text_log(text: str, level: str) -> dict:
    return {descriptor("TextLog", "text", "Text"): _utf8([text]),
            descriptor("TextLog", "level", "TextLogLevel"): _utf8([level])}


def text_document(text: str, media_type: str) -> dict:
    return {descriptor("TextDocument", "text", "Text"): _utf8([text]),
            descriptor("TextDocument", "media_type", "MediaType"): _utf8([media_type])}


def transform(scale=None, translation=None) -> dict:
    out = {}
    if translation is not None:
        out[descriptor("Transform3D", "translation", "Translation3D")] = _vec([translation], T.vec3)
    if scale is not None:
        out[descriptor("Transform3D", "scale", "Scale3D")] = _vec([scale], T.vec3)
    return out


_CHANNEL = {np.dtype(np.uint8): 6, np.dtype(np.uint16): 8}
_COLOR_MODEL = {"L": 1, "RGB": 2, "RGBA": 3}


def _image(archetype: str, pixels: np.ndarray, colour_model: str | None) -> dict:
    pixels = np.ascontiguousarray(pixels)
    h, w = pixels.shape[:2]
    buffer = pa.ListArray.from_arrays(pa.array(np.array([0, pixels.nbytes], np.int32)),
                                      pa.array(pixels.view(np.uint8).ravel(), type=pa.uint8()), type=T.buffer)
    fmt = pa.array([{"width": w, "height": h, "pixel_format": None,
                     "color_model": None if colour_model is None else _COLOR_MODEL[colour_model],
                     "channel_datatype": _CHANNEL[pixels.dtype]}], type=T.image_format)
    return {descriptor(archetype, "buffer", "ImageBuffer"): buffer, descriptor(archetype, "format", "ImageFormat"): fmt}


def image(pixels: np.ndarray, colour_model: str) -> dict:
    """An (h, w, channels) uint8 image."""
    return _image("Image", pixels, colour_model)


def segmentation_image(ids: np.ndarray, opacity: float) -> dict:
    """An (h, w) image of class ids (uint8 or uint16), coloured through the annotation context."""
    out = _image("SegmentationImage", ids, None)
    out[descriptor("SegmentationImage", "opacity", "Opacity")] = _f32([opacity])
    return out


def annotation_context(classes: list[tuple[int, str, tuple]]) -> dict:
    """(class id, label, RGBA) per class."""
    packed = rgba([c for _, _, c in classes]) if classes else np.zeros(0, np.uint32)
    items = [{"class_id": int(i), "class_description": {"info": {"id": int(i), "label": label, "color": int(col)},
                                                        "keypoint_annotations": [], "keypoint_connections": []}}
             for (i, label, _), col in zip(classes, packed)]
    return {descriptor("AnnotationContext", "context", "AnnotationContext"): pa.array([items], type=T.annotation_context)}


def line_strips(strips: list[np.ndarray], colours, radius: float) -> dict:
    """One row of line strips (each an (n, 2) array), with one colour per strip."""
    lengths = [len(s) for s in strips]
    return {descriptor("LineStrips2D", "strips", "LineStrip2D"): _strips(np.concatenate(strips), lengths),
            descriptor("LineStrips2D", "radii", "Radius"): _f32(np.full(len(strips), radius)),
            descriptor("LineStrips2D", "colors", "Color"): _u32(rgba(colours))}


# -- archetypes: columns of many rows (send_columns) -----------------------------------------------

def scalars_column(values_: np.ndarray) -> dict:
    v = pa.array(np.ascontiguousarray(values_, np.float64), type=pa.float64())
    return {descriptor("Scalars", "scalars", "Scalar"): _rows(v, np.ones(len(values_), np.int64))}


def strips_column(points: np.ndarray, strip_lengths: np.ndarray, per_row: list[int], colours: np.ndarray,
                  radius: float) -> dict:
    """Rows of line strips: `per_row` strips per row, `strip_lengths` points per strip, one colour per strip."""
    n = int(sum(per_row))
    return {descriptor("LineStrips2D", "strips", "LineStrip2D"): _rows(_strips(points, strip_lengths), per_row),
            descriptor("LineStrips2D", "radii", "Radius"): _rows(_f32(np.full(n, radius)), per_row),
            descriptor("LineStrips2D", "colors", "Color"): _rows(_u32(rgba(colours)), per_row)}


def points_column(positions: np.ndarray, per_row: list[int], colours: np.ndarray, radii: np.ndarray,
                  labels: list[str] | None = None) -> dict:
    out = {descriptor("Points2D", "positions", "Position2D"): _rows(_vec(positions, T.vec2), per_row),
           descriptor("Points2D", "radii", "Radius"): _rows(_f32(radii), per_row),
           descriptor("Points2D", "colors", "Color"): _rows(_u32(rgba(colours)), per_row)}
    if labels is not None:
        out[descriptor("Points2D", "labels", "Text")] = _rows(_utf8(labels), per_row)
    return out


def boxes_column(centres: np.ndarray, half_sizes: np.ndarray, per_row: list[int], colours: np.ndarray,
                 labels: list[str], radius: float) -> dict:
    n = int(sum(per_row))
    return {descriptor("Boxes2D", "half_sizes", "HalfSize2D"): _rows(_vec(half_sizes, T.vec2), per_row),
            descriptor("Boxes2D", "centers", "Position2D"): _rows(_vec(centres, T.vec2), per_row),
            descriptor("Boxes2D", "colors", "Color"): _rows(_u32(rgba(colours)), per_row),
            descriptor("Boxes2D", "radii", "Radius"): _rows(_f32(np.full(n, radius)), per_row),
            descriptor("Boxes2D", "labels", "Text"): _rows(_utf8(labels), per_row)}


def values_column(archetype: str, per_row: list[int], **components) -> dict:
    """Rows of a gaps archetype's values: each component's instances concatenated over the rows."""
    return {descriptor(archetype, k): _rows(value_array(v), per_row) for k, v in components.items()}


# -- a recording stream -----------------------------------------------------------------------------

class Stream:
    """One Rerun recording stream (the SDK's native one): what `rerun.RecordingStream` does for the view."""

    def __init__(self, application_id: str, recording_id: str, *, rows_per_chunk: int | None = None) -> None:
        load()
        config = bindings.ChunkBatcherConfig(flush_num_rows=rows_per_chunk) if rows_per_chunk else None
        self.native = bindings.new_recording(application_id=application_id, recording_id=recording_id,
                                             make_default=False, make_thread_default=False, default_enabled=True,
                                             send_properties=False, batcher_config=config)
        self.application_id = application_id
        bindings.set_log_time_enabled(False, recording=self.native)
        bindings.set_log_tick_enabled(False, recording=self.native)
        self._storage = None

    def to_memory(self) -> None:
        """Encode the recording in memory (`read()` returns the .rrd bytes)."""
        self._storage = bindings.binary_stream(recording=self.native)

    def connect(self, url: str) -> None:
        """Stream to a viewer's gRPC endpoint (rerun+http://127.0.0.1:PORT/proxy)."""
        bindings.connect_grpc(url, recording=self.native)

    def at(self, **sequences: int) -> None:
        bindings.reset_time(recording=self.native)
        for name, value in sequences.items():
            bindings.set_time_sequence(name, int(value), recording=self.native)

    def log(self, entity: str, components: dict, *, static: bool = False) -> None:
        bindings.log_arrow_msg(entity, components=components, static_=static, recording=self.native)

    def send_columns(self, entity: str, times: dict[str, np.ndarray], components: dict) -> None:
        timelines = {name: pa.array(np.ascontiguousarray(t, np.int64), type=pa.int64()) for name, t in times.items()}
        bindings.send_arrow_chunk(entity, timelines=timelines, components=components, recording=self.native)

    def send_property(self, name: str, components: dict) -> None:
        self.log(bindings.new_property_entity_path([name]), components, static=True)

    def send_recording_name(self, name: str) -> None:
        bindings.send_recording_name(name, recording=self.native)

    def send_blueprint(self, blueprint: "Blueprint", *, make_active: bool, make_default: bool = True) -> None:
        bindings.send_blueprint(blueprint.storage(self.application_id), make_active, make_default,
                                recording=self.native)

    def flush(self, timeout: float) -> None:
        bindings.flush(timeout_sec=timeout, recording=self.native)

    def disconnect(self) -> None:
        bindings.disconnect(recording=self.native)

    def read(self, *, flush: bool = True, timeout: float = 60.0) -> bytes:
        return self._storage.read(flush=flush, flush_timeout_sec=timeout) or b""


# -- the blueprint ----------------------------------------------------------------------------------

@dataclass
class View:
    """A view: kind is Rerun's view class (TimeSeries, 2D, TextLog, TextDocument)."""

    kind: str
    origin: str
    name: str
    contents: list[str] = field(default_factory=lambda: ["$origin/**"])
    legend: bool | None = None  # TimeSeries: the plot legend shown or not
    y_range: tuple[float, float] | None = None  # TimeSeries: a fixed y range
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None  # 2D: the visible (x, y) ranges


@dataclass
class Container:
    kind: str  # Horizontal or Vertical
    items: list
    shares: list[float] | None = None  # column shares of a Horizontal, row shares of a Vertical


_CONTAINER_KIND = {"Tabs": 1, "Horizontal": 2, "Vertical": 3, "Grid": 4}
_PANEL_STATE = {"hidden": 1, "collapsed": 2, "expanded": 3}
_PLAY_STATE = {"paused": 1, "playing": 2, "following": 3}


@dataclass
class Blueprint:
    root: Container
    timeline: str
    time_panel: str = "collapsed"
    play_state: str = "following"
    blueprint_panel: str = "collapsed"
    selection_panel: str = "collapsed"

    def storage(self, application_id: str):
        """The blueprint store, logged as `rerun.blueprint` logs it, ready for `bindings.send_blueprint`."""
        stream = bindings.new_blueprint(application_id=application_id, make_default=False, make_thread_default=False,
                                        default_enabled=True)
        bindings.set_log_time_enabled(False, recording=stream)
        storage = bindings.memory_recording(recording=stream)
        bindings.set_time_sequence("blueprint", 0, recording=stream)

        def log(entity, components, static=False):
            bindings.log_arrow_msg(entity, components=components, static_=static, recording=stream)

        def bp(archetype, name, kind):
            return descriptor(archetype, name, kind, blueprint=True)

        def place(item, path: str) -> str:
            ident = uuid.uuid5(uuid.NAMESPACE_URL, f"gaps-blueprint:{application_id}:{path}")
            if isinstance(item, View):
                entity = f"view/{ident}"
                log(entity, {bp("ViewBlueprint", "class_identifier", "ViewClass"): _utf8([item.kind]),
                             bp("ViewBlueprint", "display_name", "Name"): _utf8([item.name]),
                             bp("ViewBlueprint", "space_origin", "ViewOrigin"): _utf8([item.origin])})
                log(f"{entity}/ViewContents", {bp("ViewContents", "query", "QueryExpression"): _utf8(item.contents)})
                if item.legend is not None:
                    log(f"{entity}/PlotLegend", {bp("PlotLegend", "visible", "Visible"):
                                                 pa.array([bool(item.legend)], type=pa.bool_())})
                if item.y_range is not None:
                    log(f"{entity}/ScalarAxis", {bp("ScalarAxis", "range", "Range1D"):
                                                 pa.FixedSizeListArray.from_arrays(
                                                     pa.array(list(map(float, item.y_range)), type=pa.float64()),
                                                     type=T.range1)})
                if item.bounds is not None:
                    (x0, x1), (y0, y1) = item.bounds
                    log(f"{entity}/VisualBounds2D", {bp("VisualBounds2D", "range", "VisualBounds2D"): pa.array(
                        [{"x_range": [float(x0), float(x1)], "y_range": [float(y0), float(y1)]}], type=T.visual_bounds)})
                return entity
            entity = f"container/{ident}"
            contents = [place(child, f"{path}/{i}") for i, child in enumerate(item.items)]
            comps = {bp("ContainerBlueprint", "container_kind", "ContainerKind"):
                     pa.array([_CONTAINER_KIND[item.kind]], type=pa.uint8()),
                     bp("ContainerBlueprint", "contents", "IncludedContent"): _utf8(contents)}
            if item.shares is not None:
                which = ("col_shares", "ColumnShare") if item.kind == "Horizontal" else ("row_shares", "RowShare")
                comps[bp("ContainerBlueprint", *which)] = _f32(item.shares)
            log(entity, comps)
            return entity

        root = place(self.root, "root")
        log("viewport", {bp("ViewportBlueprint", "root_container", "RootContainer"): pa.FixedSizeListArray.from_arrays(
            pa.array(np.frombuffer(uuid.UUID(root.split("/")[1]).bytes, np.uint8), type=pa.uint8()), type=T.uuid)})
        for panel, state in (("blueprint_panel", self.blueprint_panel), ("selection_panel", self.selection_panel)):
            log(panel, {bp("PanelBlueprint", "state", "PanelState"): pa.array([_PANEL_STATE[state]], type=pa.uint8())})
        log("time_panel", {bp("TimePanelBlueprint", "state", "PanelState"): pa.array([_PANEL_STATE[self.time_panel]],
                                                                                      type=pa.uint8()),
                           bp("TimePanelBlueprint", "timeline", "TimelineName"): _utf8([self.timeline])})
        log("time_panel", {bp("TimePanelBlueprint", "play_state", "PlayState"):
                           pa.array([_PLAY_STATE[self.play_state]], type=pa.uint8())}, static=True)
        return storage
