"""Frames -> a Rerun recording (.rrd): the data, the plot canvases and the default blueprint.

Stage 2 of the Rerun view (stage 1, events -> frames, is `recorders.rerun_recorder.ViewFrames`;
docs/rerun.md lists what is drawn). Rerun's 2-D views have no axes and keep a 1:1 aspect ratio,
so every 2-D panel here is a *canvas*: data are mapped onto a fixed 1.6 x 1 rectangle with
separate x and y scales, and the frame, grid, tick marks and tick labels are drawn with it.
Series, bars and text use Rerun's own plots (time series, bar charts), which have real axes.

The Rerun data are built by `recorders.rerun_native` (arrow arrays through the SDK's native core;
the SDK's Python classes are never imported here). Per-iteration rows are buffered and sent in
columns, one call per entity, every `flush_iterations` (and `flush_seconds`, if set) and at the
end. The SDK encodes the recording in memory; `close()` writes it whole through
`recorders.output.OutputFile`: beside the target, every write checked, the SDK's flush bounded by
`FLUSH_TIMEOUT`, renamed into place once complete. A .rrd is complete or absent, never cut. A
writer may also stream the same recording to a live viewer (`live=`), with its own flushes.

This module imports neither `gaps` nor the Rerun SDK at module level: `serve()` is the writer
process of `gaps train` (frames on a pipe, see `write_frame`), a fork of the trainer or
`python -m recorders.rerun_rrd`.
"""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import struct
import sys
import time
import uuid

import numpy as np

from . import rerun_native as rn
from .output import OutputFile


APPLICATION_ID = "gaps"
ITERATION, EPOCH, SEARCH = "iteration", "epoch", "search"
W, H = 1.6, 1.0  # canvas size (scene units); y grows downwards in Rerun, the canvas maps data y upwards
BOUNDS = dict(x_range=[-0.24, W + 0.05], y_range=[-0.1, H + 0.17])
BOUNDS_LEGEND = dict(x_range=[-0.24, W + 0.3], y_range=[-0.1, H + 0.17])
RUN_KEYS = ("command_line", "git_commit", "git_dirty")  # of the `gaps.run` metadata, shown as properties
LABELED_REGIONS = 16  # region outlines carry "r<m>" up to this many regions
IMAGE_SHAPE = (100, 160)  # rows, columns of the 2-D partition fill
ANGLE_BINS = 18
SEARCH_Y, SEARCH_BELOW = (-0.55, math.pi + 0.1), -0.3  # y range of the search canvas; where untested candidates sit

# Colours (RGBA) that read on the viewer's light and dark themes.
GREEN, RED, GREY, GOLD = (30, 160, 70, 255), (215, 60, 40, 255), (140, 140, 140, 255), (240, 170, 0, 255)
FRAME, GRID, TRAJ = (110, 110, 110, 255), (200, 200, 200, 255), (70, 120, 190, 255)
BAND_A, BAND_B, CURVE = (214, 228, 245, 255), (238, 238, 238, 255), (230, 110, 0, 255)
SERIES = {  # entity -> (name in the hover, colour, line width)
    "metrics/J": ("J (batch mean discounted return)", (20, 120, 60, 255), 1.5),
    "metrics/J_band/upper": ("J + 2 standard errors", (150, 205, 160, 255), 0.75),
    "metrics/J_band/lower": ("J - 2 standard errors", (150, 205, 160, 255), 0.75),
    "metrics/J_star": ("J* of the best linear policy (exact)", (200, 40, 40, 255), 1.0),
    "metrics/J_stderr": ("standard error of J", (120, 120, 120, 255), 1.0),
    "metrics/grad_norm": ("|mean gradient|", (150, 90, 20, 255), 1.0),
    "metrics/step_size": ("step size", (90, 60, 170, 255), 1.5),
    "metrics/convergence_statistic": ("convergence statistic T", (90, 90, 90, 255), 1.0),
    "metrics/convergence/log10_T": ("log10 T", (40, 100, 170, 255), 1.0),
    "metrics/convergence/log10_threshold": ("log10 threshold", (200, 40, 40, 255), 1.0),
    "size/regions": ("regions", (40, 100, 170, 255), 1.5),
    "size/parameters": ("parameters", (230, 130, 20, 255), 1.5),
    "split_test/alpha": ("alpha", (200, 40, 40, 255), 1.0),
}
POINT_SERIES = {  # entity -> (name, colour, marker size): one value per search
    "split_test/p_min": ("smallest Rayleigh p of a search", (120, 120, 120, 255), 2.5),
    "split_test/p_chosen": ("Rayleigh p of the chosen split", GOLD, 4.5),
    "split_test/valid_candidates": ("valid candidates of a search", GREEN, 2.5),
}
SCALARS = ("metrics/J", "metrics/J_stderr", "metrics/J_band/upper", "metrics/J_band/lower", "metrics/grad_norm",
           "metrics/step_size", "metrics/convergence_statistic", "metrics/convergence/log10_T",
           "metrics/convergence/log10_threshold", "size/regions", "size/parameters", "metrics/J_star")
# Drawn series that stay constant between changes: a point where the value changes, the one before it
# (so that the line steps), and the last of each flush. A plot draws every point it is given on every
# frame; these five would otherwise be 5 of the 12 lines of 1000 points a 1000-iteration run draws.
# Their value at any iteration is still the latest point at or before it (as Rerun queries it).
STEP_SERIES = frozenset({"metrics/J_star", "metrics/convergence/log10_threshold", "metrics/step_size", "size/regions",
                         "size/parameters", "split_test/alpha"})


def step_points(values: np.ndarray, continued: bool, final: bool) -> np.ndarray:
    """Which points of a step series to keep (a mask): the first (unless `continued`: values[0] is the
    last point of the previous flush), each change and the point before it, and with `final` the last."""
    change = np.zeros(len(values), bool)
    change[0] = not continued
    change[1:] = values[1:] != values[:-1]
    keep = change.copy()
    keep[:-1] |= change[1:]
    keep[-1] |= final
    return keep


def region_values(theta: np.ndarray, base_family: str, n_regions: int) -> np.ndarray:
    """(M, C) what each region's policy does: Gaussian action means, or the softmax expected action index."""
    rows = np.asarray(theta, dtype=np.float64).reshape(n_regions, -1)
    if base_family == "softmax":
        logits = np.concatenate([rows, np.zeros((n_regions, 1))], axis=1)
        logits -= logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        return (p * np.arange(p.shape[1])).sum(axis=1, keepdims=True)
    return rows


def clipped_boxes(low: np.ndarray, high: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Region boxes with infinite (or out-of-range) bounds clipped to the visited range [lo, hi]."""
    return np.clip(low, lo, hi), np.clip(high, lo, hi)


# -- frames on a pipe ---------------------------------------------------------------------------

_LENGTHS = struct.Struct("<II")  # header bytes, payload bytes


def write_frame(stream, kind: str, fields: dict) -> None:
    """One frame: JSON header (kind, plain values, array dtypes/shapes) + the arrays' raw bytes."""
    values, arrays, blobs = {}, [], []
    for name, v in fields.items():
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            arrays.append([name, a.dtype.str, list(a.shape)])
            blobs.append(a.tobytes())
        else:
            values[name] = v
    header = json.dumps({"kind": kind, "values": values, "arrays": arrays}).encode()
    payload = b"".join(blobs)
    stream.write(_LENGTHS.pack(len(header), len(payload)) + header + payload)


def read_frame(stream) -> tuple[str, dict] | None:
    """The next frame, or None at the end of the stream (or at a frame cut short)."""
    head = stream.read(_LENGTHS.size)
    if len(head) < _LENGTHS.size:
        return None
    n_header, n_payload = _LENGTHS.unpack(head)
    header, payload = stream.read(n_header), stream.read(n_payload)
    if len(header) < n_header or len(payload) < n_payload:
        return None
    return _decode_frame(header, payload)


def _decode_frame(header: bytes, payload: bytes) -> tuple[str, dict]:
    h = json.loads(header)
    fields, offset = dict(h["values"]), 0
    for name, dtype, shape in h["arrays"]:
        dt = np.dtype(dtype)
        if dt.kind not in "biuf":  # numbers and booleans only
            raise ValueError(f"frame field {name}: dtype {dtype} not allowed")
        size = dt.itemsize * math.prod(shape)
        fields[name] = np.frombuffer(payload, dtype=dt, count=math.prod(shape), offset=offset).reshape(shape)
        offset += size
    return h["kind"], fields


# -- canvas -------------------------------------------------------------------------------------

def nice_ticks(lo: float, hi: float, target: int = 5) -> tuple[np.ndarray, float]:
    """Round tick values (steps of 1, 2, 2.5 or 5 x 10^k) inside [lo, hi], and the step."""
    span = hi - lo if hi > lo else 1.0
    raw = span / target
    mag = 10.0 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10)), key=lambda x: abs(math.log(x / raw)))
    first = math.ceil(lo / step - 1e-9) * step
    ticks = first + step * np.arange(int(math.floor((hi - first) / step + 1e-9)) + 1)
    return ticks[(ticks >= lo - 1e-12 * span) & (ticks <= hi + 1e-12 * span)], step


def tick_label(v: float, step: float) -> str:
    if abs(v) < step * 1e-6:
        return "0"
    if step >= 1e5 or step < 1e-3:
        return f"{v:.3g}"
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) + (1 if round(step / 10 ** math.floor(math.log10(step)), 3) == 2.5 else 0)
    return f"{v:.{decimals}f}"


def padded(lo: float, hi: float, pad: float = 0.04) -> tuple[float, float]:
    """A finite, non-empty range around [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return -1.0, 1.0
    if hi - lo <= 1e-12 * max(1.0, abs(lo)):
        return lo - 0.5, hi + 0.5
    p = pad * (hi - lo)
    return lo - p, hi + p


class Canvas:
    """Data (x, y) in [x0, x1] x [y0, y1] -> scene coordinates on the W x H canvas, y upwards."""

    def __init__(self, xlim: tuple[float, float], ylim: tuple[float, float]) -> None:
        self.x0, self.x1 = map(float, xlim)
        self.y0, self.y1 = map(float, ylim)

    def cx(self, x) -> np.ndarray:
        return (np.asarray(x, np.float64) - self.x0) / (self.x1 - self.x0) * W

    def cy(self, y) -> np.ndarray:
        return (self.y1 - np.asarray(y, np.float64)) / (self.y1 - self.y0) * H

    def xy(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float64)
        return np.stack([self.cx(p[:, 0]), self.cy(p[:, 1])], axis=1).astype(np.float32)

    def key(self) -> tuple:
        return (round(self.x0, 12), round(self.x1, 12), round(self.y0, 12), round(self.y1, 12))

    def axes(self, xlabel: str, ylabel: str, yticks: list[tuple[float, str]] | None = None,
             xticks: list[tuple[float, str]] | None = None):
        """(strips: list of (n, 2) arrays, colours, label positions (n, 2), label texts) of frame, grid and ticks."""
        if xticks is None:
            xt, xs = nice_ticks(self.x0, self.x1)
            xticks = [(v, tick_label(v, xs)) for v in xt]
        if yticks is None:
            yt, ys = nice_ticks(self.y0, self.y1)
            yticks = [(v, tick_label(v, ys)) for v in yt]
        strips, colours, pos, text = [], [], [], []
        for v, label in xticks:
            c = float(self.cx(v))
            strips += [np.array([[c, 0.0], [c, H]]), np.array([[c, H], [c, H + 0.02]])]
            colours += [GRID, FRAME]
            pos.append([c, H + 0.07])
            text.append(label)
        for v, label in yticks:
            c = float(self.cy(v))
            strips += [np.array([[0.0, c], [W, c]]), np.array([[-0.02, c], [0.0, c]])]
            colours += [GRID, FRAME]
            pos.append([-0.11, c + 0.012])
            text.append(label)
        strips.append(np.array([[0, 0], [W, 0], [W, H], [0, H], [0, 0]], np.float64))
        colours.append(FRAME)
        for p, t in (([W / 2, H + 0.145], xlabel), ([0.0, -0.045], ylabel)):
            if t:  # an empty title is left out (the search canvas has its own title there)
                pos.append(p)
                text.append(t)
        return strips, colours, np.array(pos, np.float32), text


# -- colour maps --------------------------------------------------------------------------------

def _lut(stops: list[tuple[int, int, int]], n: int = 256) -> np.ndarray:
    s = np.array(stops, np.float64)
    t = np.linspace(0, len(s) - 1, n)
    i = np.minimum(t.astype(int), len(s) - 2)
    rgb = s[i] + (t - i)[:, None] * (s[i + 1] - s[i])
    return np.concatenate([rgb.round(), np.full((n, 1), 255.0)], axis=1).astype(np.uint8)


DIVERGING = _lut([(59, 76, 192), (221, 221, 221), (180, 4, 38)])  # blue < 0 < red
SEQUENTIAL = _lut([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)])  # viridis-like


def colour_scale(values: np.ndarray, signed: bool) -> tuple[np.ndarray, float, float]:
    """RGBA per value and the scale's (low, high): symmetric around 0 when signed, else [0, max]."""
    v = np.where(np.isfinite(values), values, 0.0)
    top = float(np.abs(v).max(initial=0.0)) or 1.0
    if signed:
        idx = np.rint((v / top + 1.0) / 2.0 * (len(DIVERGING) - 1)).astype(np.int64)
        return DIVERGING[np.clip(idx, 0, len(DIVERGING) - 1)], -top, top
    idx = np.rint(v / top * (len(SEQUENTIAL) - 1)).astype(np.int64)
    return SEQUENTIAL[np.clip(idx, 0, len(SEQUENTIAL) - 1)], 0.0, top


# -- buffered rows --------------------------------------------------------------------------------

class Rows:
    """Rows of one entity waiting to be sent with one `send_columns` call."""

    def __init__(self, kind: str) -> None:
        self.kind = kind  # "scalars", "points", "strips", "boxes", "dynamic"
        self.times: list[tuple] = []
        self.parts: dict[str, list] = {}

    def add(self, times: tuple, **components) -> None:
        self.times.append(times)
        for name, value in components.items():
            self.parts.setdefault(name, []).append(value)


class _Target:
    """One recording stream the writer feeds (the file's, or a live viewer's), what waits to be sent to
    it, and what it was last sent (canvases, images: sent again only when they change).

    Per-iteration rows are sent every `flush_iterations` iterations or `flush_seconds` seconds. A live
    target (`live=True`) gets the state view at most once per flush, the newest (and at every split)."""

    def __init__(self, stream, flush_iterations: float, flush_seconds: float, live: bool = False) -> None:
        self.stream = stream
        self.flush_iterations, self.flush_seconds = flush_iterations, flush_seconds
        self.live = live
        self.rows: dict[str, Rows] = {}
        self.scalars: list[tuple[int, int, list[float]]] = []  # per iteration: (iteration, epoch, values in SCALARS order)
        self.pending = 0
        self.last_flush = time.monotonic()
        self.canvas_keys: dict[str, tuple] = {}
        self.images: dict[str, bytes] = {}
        self.held_draw: dict | None = None  # live: the newest state view not sent yet
        self.last_step: dict[str, tuple] = {}  # the last point of each step series (see _send_steps)

    def due(self) -> bool:
        return self.pending >= self.flush_iterations or time.monotonic() - self.last_flush >= self.flush_seconds


# -- the writer ---------------------------------------------------------------------------------

FLUSH_TIMEOUT = 60.0  # seconds the SDK may take to finish encoding the recording at close before it is an error
LIVE_SECONDS = 1.0  # a live viewer gets the buffered rows this often (a page takes in few large chunks faster than many)
LIVE_TIMEOUT = 10.0  # seconds a live viewer may take to accept the end of the stream (then it is left)


def application_id(env: str, algo: str) -> str:
    """One Rerun application per (environment, algorithm): Rerun keeps one blueprint per application,
    and the views of an lqr1d and an lqr2d run (or of GAPS and GPOMDP) have different layouts."""
    return f"{APPLICATION_ID} {env} {algo}"


def recording_name(env: str, algo: str, seed) -> str:
    return f"{env}/{algo}/seed{seed}"


class RrdWriter:
    """Receives frames (`frame(kind, fields)`); `close()` writes the .rrd (raises OSError naming the
    file if it cannot: then nothing is written, and an existing file stays as it was).

    path=None writes no file (a live view only). live: the gRPC URL of a viewer
    (rerun+http://127.0.0.1:PORT/proxy) that gets the same recording as it is made, its rows at
    least every `live_seconds`; the file's chunks do not depend on it, and a viewer that goes
    away changes nothing in the file."""

    def __init__(self, path: str | None, *, metadata: dict, flush_seconds: float | None = None,
                 flush_iterations: int = 1000, recording_id: str | None = None, color_by: str | int = "norm",
                 force: bool = False, live: str | None = None, live_seconds: float = LIVE_SECONDS) -> None:
        rn.load()  # pyarrow and the SDK's native core: only the process that writes pays for them
        self.path = path
        self._output = OutputFile.create(path, force=force) if path is not None else None  # held (locked) until close
        self.metadata = metadata or {}
        self.flush_seconds = math.inf if flush_seconds is None else flush_seconds
        self.flush_iterations = flush_iterations
        self.recording_id = recording_id
        self.color_by = color_by
        self.live, self.live_seconds = live, live_seconds
        self._file: _Target | None = None
        self._live: _Target | None = None
        self._targets: list[_Target] = []
        self._t: _Target | None = None  # the target the frame being handled goes to
        self._split_at = -1  # the iteration of the last split
        self._last_iteration = -1
        self._last_epoch = 0
        self.record_identity = ""  # which record the view shows (`recorders.mcap_reader.record_identity`)

    # -- frames ----------------------------------------------------------------------------------

    def frame(self, kind: str, f: dict) -> None:
        """Each target handles each frame on its own (its own chunking and change tracking)."""
        handle = getattr(self, "_" + kind)
        if kind == "start":
            self._open_targets(f)
        if kind == "split":  # a held state view is drawn first, with the partition it was made for
            for t in self._targets:
                if t.held_draw is not None:
                    self._t, (held, t.held_draw) = t, (t.held_draw, None)
                    self._draw(held)
        for t in self._targets:
            self._t = t
            if kind == "draw" and t.live and f["iteration"] != self._split_at:
                t.held_draw = f  # sent at the target's next flush, unless a newer one replaces it
                continue
            handle(f)

    def _record(self, f: dict) -> None:
        self.record_identity = str(f["identity"])

    @property
    def iterations(self) -> int:
        """Iterations received (the last one's index + 1)."""
        return self._last_iteration + 1

    def close(self) -> None:
        try:
            self._close_file()
        finally:
            self._close_live()

    def _close_file(self) -> None:
        try:
            target, self._file = self._file, None
            if target is None:
                return
            self._flush(target, final=True)
            stream = target.stream
            stream.send_property("view", rn.values("gaps.View", record=self.record_identity, iterations=self.iterations))
            try:
                stream.flush(FLUSH_TIMEOUT)
                stream.disconnect()  # ends the stream with the .rrd footer
                data = stream.read(flush=True, timeout=FLUSH_TIMEOUT)
            except RuntimeError as e:  # the SDK's timeout, or a failed flush
                raise OSError(errno.ETIMEDOUT, f"the Rerun SDK did not finish the recording ({e}); nothing was written",
                              self.path) from None
            try:
                self._output.write(data)
                self._output.publish()
            except FileExistsError:
                raise  # created by another process meanwhile: never overwritten
            except OSError as e:
                raise OSError(e.errno, f"{e.strerror}; nothing was written (a view is written whole)", self.path) from None
        finally:
            if self._output is not None:
                self._output.close()

    def _close_live(self) -> None:
        target, self._live = self._live, None
        if target is None:
            return
        try:  # the viewer keeps what it got; one that went away (closed, crashed) does not stop anything
            self._flush(target, final=True)
            target.stream.flush(LIVE_TIMEOUT)
        except RuntimeError:
            pass
        finally:
            target.stream.disconnect()

    def discard(self) -> None:
        """Close without writing anything: no .rrd appears (an existing one stays as it was)."""
        if self._file is not None:
            stream, self._file = self._file.stream, None
            stream.disconnect()
            stream.read(flush=False)  # drained, so the SDK does not warn about dropped data
        if self._output is not None:
            self._output.close()
        self._close_live()

    def _times(self, iteration: int, epoch: int, search: int | None = None) -> tuple:
        return (int(iteration), int(epoch)) if search is None else (int(iteration), int(epoch), int(search))

    def _at(self, iteration: int, epoch: int, search: int | None = None) -> None:
        times = {ITERATION: iteration, EPOCH: epoch} if search is None else {ITERATION: iteration, EPOCH: epoch,
                                                                             SEARCH: search}
        self._t.stream.at(**times)

    def _log(self, entity: str, components: dict, *, static: bool = False) -> None:
        self._t.stream.log(entity, components, static=static)

    def _buffer(self, entity: str, kind: str, times: tuple, **components) -> None:
        t = self._t
        rows = t.rows.get(entity)
        if rows is None or (rows.times and len(rows.times[0]) != len(times)):
            if rows is not None:  # another index set: send what is there first
                self._send(t, entity, rows)
            rows = t.rows[entity] = Rows(kind)
        rows.add(times, **components)

    # -- start -----------------------------------------------------------------------------------

    def _open_targets(self, f: dict) -> None:
        c = f["config"]
        self.dS, self.dA, self.axes = f["state_dim"], f["action_dim"], f["axes"]
        self.piecewise, self.family = f["policy_kind"] == "piecewise", f["base_family"]
        self.iterations_planned, self.horizon = c["iterations"], c["horizon"]
        self.threshold = c["convergence_threshold"]
        self.boxes = (f["low"], f["high"]) if self.piecewise else None
        self.J_star = f.get("J_star")
        meta = self.metadata
        run_meta = {k: str(meta.get("gaps.run", {}).get(k, "")) for k in RUN_KEYS}
        versions = {k: str(v) for k, v in meta.get("gaps.versions", {}).items()}
        config_json = json.dumps(c, sort_keys=True)
        rid = self.recording_id or str(
            uuid.uuid5(uuid.NAMESPACE_URL, "gaps-run:" + json.dumps([config_json, run_meta, versions], sort_keys=True)))
        self.run_meta, self.versions = run_meta, versions
        app = application_id(c["env"], c["algo"])
        if self._output is not None:
            # One chunk per direct log call: the rare direct logs never merge by wall-clock ticks, so the
            # chunking depends only on the frames (and on flush_seconds, if set, for the buffered columns).
            stream = rn.Stream(app, rid, rows_per_chunk=1)
            stream.to_memory()  # close() writes the file whole
            self._file = _Target(stream, self.flush_iterations, self.flush_seconds)
        if self.live is not None:
            stream = rn.Stream(app, rid)
            stream.connect(self.live)
            self._live = _Target(stream, math.inf, self.live_seconds, live=True)
        self._targets = [t for t in (self._file, self._live) if t is not None]

    def _start(self, f: dict) -> None:
        c, t = f["config"], self._t
        run_meta, versions = self.run_meta, self.versions
        # make_active: a viewer that drew a frame of this recording before the blueprint arrived has
        # already made its own layout for the application; only an active blueprint replaces it.
        t.stream.send_blueprint(self._blueprint(f), make_active=True, make_default=True)
        t.stream.send_recording_name(recording_name(c["env"], c["algo"], c["seed"]))
        t.stream.send_property("run", rn.values(
            "gaps.Run", env=f["env_name"], algo=c["algo"], seed=c["seed"], state_dim=self.dS, action_dim=self.dA,
            discrete_actions=f["discrete_actions"], policy_kind=f["policy_kind"], base_family=self.family,
            params_per_region=f["params_per_region"], **run_meta))
        # Text per setting, strings as they are; other values as JSON ("null" for None), so that a
        # setting's type never changes between runs.
        t.stream.send_property("config", rn.values("gaps.Config", **{k: v if isinstance(v, str) else json.dumps(v)
                                                                     for k, v in c.items()}))
        t.stream.send_property("split_test", rn.values("gaps.SplitTest", **f["split_test"]))
        if versions:
            t.stream.send_property("versions", rn.values("gaps.Versions", **{k.replace("-", "_"): v
                                                                             for k, v in versions.items()}))
        for entity, (name, colour, width) in SERIES.items():  # (averaging a step's two points would slope it)
            self._log(entity, rn.series_lines(name, colour, width, "Off" if entity in STEP_SERIES else None),
                      static=True)
        for entity, (name, colour, size) in POINT_SERIES.items():
            self._log(entity, rn.series_points(name, colour, size), static=True)
        self._log("run/description", rn.text_document(self._description(f, run_meta, versions), "text/markdown"),
                  static=True)
        if self.dS == 1:  # the band image (one row) always covers the whole canvas
            self._log("policy/bands", rn.transform(scale=[W / IMAGE_SHAPE[1], H / 2, 1.0]), static=True)
        if self.dS >= 2:  # the fill image always covers the whole canvas; the colour bar is fixed
            self._log("state/fill", rn.transform(scale=[W / IMAGE_SHAPE[1], H / IMAGE_SHAPE[0], 1.0]), static=True)
            lut = (DIVERGING if self._signed() else SEQUENTIAL)[::-1][:, None, :]  # top = high
            self._log("state/legend/bar", {**rn.transform(translation=[W + 0.06, 0.0, 0.0],
                                                          scale=[0.05, H / len(lut), 1.0]),
                                           **rn.image(np.ascontiguousarray(lut), "RGBA")}, static=True)
        if self.piecewise:
            hp = float(Canvas((0.0, 1.0), SEARCH_Y).cy(math.pi / 2))
            self._log("search/half_pi", rn.line_strips([np.array([[0.0, hp], [W, hp]])], [GOLD], -1.0), static=True)
        self._at(0, 0)
        self._log("log", rn.text_log(
            f"run started: {c['algo']} on {f['env_name']} (dS={self.dS}, dA={self.dA}), N={c['batch']}, H={c['horizon']}, "
            f"{c['iterations']} iterations, seed {c['seed']}", "INFO"))
        if self.piecewise:
            self._log_partition(f, 0, 0)

    def _signed(self) -> bool:
        """Colour by a signed value (one action component) or by the norm."""
        return self.dA == 1 or self.family == "softmax" or self.color_by != "norm"

    def _colour_what(self) -> str:
        if self.family == "softmax":
            return "expected action index"
        if self.dA == 1:
            return "mean action"
        if self.color_by == "norm":
            return "|mean action|"
        return f"mean action[{min(int(self.color_by), self.dA - 1)}]"

    def _region_colour_values(self, values: np.ndarray) -> np.ndarray:
        if values.shape[1] == 1:
            return values[:, 0]
        if self.color_by == "norm":
            return np.linalg.norm(values, axis=1)
        return values[:, min(int(self.color_by), values.shape[1] - 1)]

    # -- blueprint -------------------------------------------------------------------------------

    def _blueprint(self, f: dict) -> rn.Blueprint:
        c = f["config"]
        star = ", J* of the best linear policy (red)" if self.J_star is not None else ""

        def series(origin, name, contents=None, **kw):
            return rn.View("TimeSeries", origin, name, contents=contents or ["$origin/**"], legend=False, **kw)

        def canvas(origin, name, x_range, y_range):
            return rn.View("2D", origin, name, bounds=(tuple(x_range), tuple(y_range)))

        step = float(c["step_size"])
        views = [
            series("metrics", f"Return J ± 2 s.e. (green){star}",
                   contents=["metrics/J", "metrics/J_band/**", "metrics/J_star"]),
            series("metrics/grad_norm", "Gradient norm |mean gradient|"),
            series("metrics/convergence", f"Convergence: log10 T; an expansion is tried once T <= {self.threshold:g} (red)"),
            series("metrics/step_size", "Step size", y_range=(0.0, 1.2 * step if step > 0 else 1.0)),
            series("size", "Regions (blue) and parameters (orange)"),
        ]
        if self.piecewise:
            views += [series("split_test", "Split test per search: smallest p (grey), chosen p (gold), alpha (red)",
                             contents=["split_test/p_min", "split_test/p_chosen", "split_test/alpha"]),
                      series("split_test/valid_candidates", "Valid candidates per search")]
        what = self._colour_what()
        if self.dS == 1:
            middle = [canvas("policy", f"Policy now: {what} over the state (bands: regions)", **BOUNDS),
                      canvas("trajectories", "Trajectories of the batch (x: step t, y: state s)", **BOUNDS)]
        else:
            a, b = self.axes
            middle = [canvas("state", f"Partition now (x: s[{a}], y: s[{b}]; fill: {what})", **BOUNDS_LEGEND),
                      canvas("trajectories", f"Trajectories of the batch (x: s[{a}], y: s[{b}])", **BOUNDS)]
        right = []
        if self.piecewise:
            right += [canvas("search", "Latest split search: mean angle per candidate (green valid, red invalid, grey "
                             "below: too few angles)", BOUNDS["x_range"], [-0.2, H + 0.17]),
                      canvas("search_angles", "Latest search: histogram of the chosen candidate's angles (none valid: "
                             "of the candidates' mean angles)", BOUNDS["x_range"], [-0.1, H + 0.22])]
        right += [rn.View("TextLog", "log", "Log"), rn.View("TextDocument", "run", "Run")]
        shares = [1.6, 1.0, 0.9, 0.7] if self.piecewise else [1.0, 1.0]
        return rn.Blueprint(rn.Container("Horizontal", [rn.Container("Vertical", views), rn.Container("Vertical", middle),
                                                        rn.Container("Vertical", right, shares)], [1.2, 1.45, 1.15]),
                            timeline=ITERATION)

    @staticmethod
    def _description(f: dict, run_meta: dict, versions: dict) -> str:
        c = f["config"]
        lines = [f"# {c['algo']} on {f['env_name']}, seed {c['seed']}", "",
                 f"dS = {f['state_dim']}, dA = {f['action_dim']}, policy {f['policy_kind']} ({f['base_family']})", "",
                 "| setting | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in c.items()]
        if run_meta:
            lines += ["", "| run | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in run_meta.items()]
        if versions:
            lines += ["", "| package | version |", "|---|---|"] + [f"| {k} | {v} |" for k, v in versions.items()]
        return "\n".join(lines)

    # -- iterations ------------------------------------------------------------------------------

    def _iteration(self, f: dict) -> None:
        k, epoch = f["iteration"], f["epoch"]
        self._last_iteration, self._last_epoch = k, epoch
        J, se = _num(f["J"]), _num(f["J_stderr"])
        T = _num(f["convergence_statistic"])
        values = {"metrics/J": J, "metrics/J_stderr": se, "metrics/J_band/upper": J + 2 * se,
                  "metrics/J_band/lower": J - 2 * se, "metrics/grad_norm": _num(f["grad_norm"]),
                  "metrics/step_size": _num(f["step_size"]), "metrics/convergence_statistic": T,
                  "metrics/convergence/log10_T": math.log10(T) if T > 0 else math.nan,
                  "metrics/convergence/log10_threshold": math.log10(self.threshold),
                  "size/regions": float(f["regions"]), "size/parameters": float(f["parameters"]),
                  "metrics/J_star": self.J_star if self.J_star is not None else math.nan}
        row = (k, epoch, [values[e] for e in SCALARS])
        if f.get("failed_searches"):
            self._at(k, f["batch_epoch"])
            self._log("log", rn.text_log(
                f"iteration {k}: expansion attempt found no valid split ({f['failed_searches']} searches)", "WARN"))
        t = self._t
        t.scalars.append(row)
        t.pending += 1
        if t.due():
            self._flush(t)

    def _regions_now(self, f: dict):
        """(low, high, values (M, C)) of the policy in the frame, boxes clipped to the visited range."""
        lo, hi = np.asarray(f["lo"], np.float64), np.asarray(f["hi"], np.float64)
        lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
        params = np.asarray(f["params"], np.float64)
        if self.piecewise:
            low, high = self.boxes
            m = len(low)
            values = region_values(params, self.family, m)
            blo, bhi = clipped_boxes(low[:, self.axes], high[:, self.axes], lo, hi)
            return blo, bhi, values, lo, hi
        K = params.reshape(self.dA, self.dS)
        return None, None, K, lo, hi

    def _draw(self, f: dict) -> None:
        k, epoch = f["iteration"], f["epoch"]
        when = self._times(k, epoch)
        blo, bhi, values, lo, hi = self._regions_now(f)
        if self.dS == 1:
            self._draw_policy_1d(when, blo, bhi, values, lo, hi)
        else:
            self._draw_partition(when, blo, bhi, values, lo, hi)
        if "traj_points" in f:
            self._draw_trajectories(when, f, lo, hi)

    def _draw_policy_1d(self, when, blo, bhi, values, lo, hi) -> None:
        """The action-mean curve over the state, on a y-range fitted to it, regions as shaded bands."""
        if self.piecewise:
            order = np.argsort(blo[:, 0], kind="stable")
            x0, x1 = blo[order, 0], bhi[order, 0]
            v = self._region_colour_values(values)[order]
            xs = np.stack([x0, x1], axis=1).ravel()
            ys = np.repeat(v, 2)
        else:  # a = K s along the axis
            xs = np.array([lo[0], hi[0]])
            ys = self._region_colour_values(xs[:, None] * values[:, 0][None, :]) if self.dA > 1 else xs * values[0, 0]
            x0, x1, order, v = xs[:1], xs[1:], np.zeros(1, np.int64), ys[:1]
        canvas = Canvas(padded(lo[0], hi[0], 0.0), padded(float(ys.min()), float(ys.max()), 0.12))
        # Bands: one image row stretched over the canvas, each column shaded by the region it falls in.
        cols = IMAGE_SHAPE[1]
        centres = canvas.x0 + (np.arange(cols) + 0.5) / cols * (canvas.x1 - canvas.x0)
        band = np.clip(np.searchsorted(x1, centres, side="left"), 0, len(x1) - 1)
        row = np.where((band % 2 == 0)[:, None], np.array(BAND_A[:3], np.uint8), np.array(BAND_B[:3], np.uint8))
        self._at(*when)
        key = row.tobytes()
        if self._t.images.get("policy/bands") != key:  # only when the bands moved (a split, a wider visited range)
            self._t.images["policy/bands"] = key
            self._log("policy/bands", rn.image(np.ascontiguousarray(np.stack([row, row])), "RGB"))
        self._buffer("policy/values", "dynamic", when, archetype="gaps.RegionsDrawn", low=np.asarray(x0, np.float64),
                     high=np.asarray(x1, np.float64), value=np.asarray(v, np.float64), region=np.asarray(order, np.int64))
        self._buffer("policy/curve", "strips", when, points=canvas.xy(np.stack([xs, ys], axis=1)),
                     lengths=np.array([len(xs)]), colors=np.array([CURVE], np.uint8))
        wide = (canvas.cx(x1) - canvas.cx(x0)) > 0.09
        labels = [f"r{int(m)}" for m, w in zip(order, wide) if w] if self.piecewise and len(v) <= LABELED_REGIONS else []
        pos = [[float((canvas.cx(a) + canvas.cx(b)) / 2), 0.04] for a, b, w in zip(x0, x1, wide) if w][:len(labels)]
        self._buffer("policy/labels", "points", when, positions=np.array(pos, np.float32).reshape(-1, 2), labels=labels)
        self._axes_rows("policy", when, canvas, "state s", self._colour_what())

    def _draw_partition(self, when, blo, bhi, values, lo, hi) -> None:
        canvas = Canvas(padded(lo[0], hi[0], 0.0), padded(lo[1], hi[1], 0.0))
        if not self.piecewise:  # a linear policy: one box, filled by the action at its centre
            blo, bhi = lo[None, :], hi[None, :]
            values = (values @ np.zeros(self.dS))[None, :]
        v = self._region_colour_values(values)
        colours, vlo, vhi = colour_scale(v, self._signed())
        # Fill: region ids painted on a small image covering the canvas (row 0 = top), drawn in the
        # colours of an annotation context; the image changes only when the boxes or the range move.
        rows, cols = IMAGE_SHAPE
        ids = np.zeros((rows, cols), np.uint16 if len(v) >= 255 else np.uint8)
        c0 = np.floor(canvas.cx(blo[:, 0]) / W * cols + 1e-9).astype(int)
        c1 = np.ceil(canvas.cx(bhi[:, 0]) / W * cols - 1e-9).astype(int)
        r0 = np.floor(canvas.cy(bhi[:, 1]) / H * rows + 1e-9).astype(int)
        r1 = np.ceil(canvas.cy(blo[:, 1]) / H * rows - 1e-9).astype(int)
        for m in range(len(v)):
            ids[max(r0[m], 0):min(r1[m], rows), max(c0[m], 0):min(c1[m], cols)] = m + 1
        self._at(*when)
        self._log("state", rn.annotation_context([(m + 1, f"r{m}", tuple(int(x) for x in colours[m]))
                                                  for m in range(len(v))]))
        key = ids.tobytes()
        if self._t.images.get("state/fill") != key:
            self._t.images["state/fill"] = key
            self._log("state/fill", rn.segmentation_image(ids, 1.0))
        self._buffer("state/values", "dynamic", when, archetype="gaps.RegionsDrawn", low=np.asarray(blo, np.float64),
                     high=np.asarray(bhi, np.float64), value=np.asarray(v, np.float64))
        a = canvas.xy(blo)
        b = canvas.xy(bhi)
        centres, half = (a + b) / 2, np.abs(b - a) / 2
        self._buffer("state/regions", "boxes", when, centers=centres, half_sizes=half,
                     colors=np.tile(np.array([FRAME], np.uint8), (len(v), 1)), labels=[""] * len(v))
        big = (half[:, 0] > 0.06) & (half[:, 1] > 0.04)  # "r<m>" at the centre of the boxes a label fits in
        if not self.piecewise or len(v) > LABELED_REGIONS:
            big[:] = False
        self._buffer("state/labels", "points", when, positions=centres[big].reshape(-1, 2),
                     labels=[f"r{m}" for m in np.flatnonzero(big)])
        ticks = [(t, tick_label(t, step)) for t, step in [(x, nice_ticks(vlo, vhi, 4)[1]) for x in nice_ticks(vlo, vhi, 4)[0]]]
        pos = np.array([[W + 0.2, float(H * (vhi - t) / (vhi - vlo))] for t, _ in ticks] + [[W + 0.085, -0.045]], np.float32)
        self._buffer("state/legend/labels", "points", when, positions=pos, labels=[s for _, s in ticks] + [self._colour_what()])
        a0, a1 = self.axes
        self._axes_rows("state", when, canvas, f"s[{a0}]", f"s[{a1}]")

    def _draw_trajectories(self, when, f: dict, lo, hi) -> None:
        pts, t, lengths = f["traj_points"], f["traj_t"], f["traj_lengths"]
        if self.dS == 1:
            canvas = Canvas((0.0, float(self.horizon)), padded(lo[0], hi[0]))
            xy = canvas.xy(np.stack([t.astype(np.float64), pts[:, 0]], axis=1))
            self._axes_rows("trajectories", when, canvas, "step t", "state s")
        else:
            canvas = Canvas(padded(lo[0], hi[0], 0.0), padded(lo[1], hi[1], 0.0))
            xy = canvas.xy(pts)
            a0, a1 = self.axes
            self._axes_rows("trajectories", when, canvas, f"s[{a0}]", f"s[{a1}]")
        self._buffer("trajectories/states", "strips", when, points=xy, lengths=np.asarray(lengths),
                     colors=np.tile(np.array([TRAJ], np.uint8), (len(lengths), 1)))

    def _axes_rows(self, root: str, when, canvas: Canvas, xlabel: str, ylabel: str, yticks=None, xticks=None) -> None:
        """Frame, grid, ticks and labels of a canvas, logged only when its ranges or labels changed."""
        key = (canvas.key(), xlabel, ylabel)
        if self._t.canvas_keys.get(root) == key:
            return
        self._t.canvas_keys[root] = key
        strips, colours, pos, text = canvas.axes(xlabel, ylabel, yticks, xticks)
        self._buffer(f"{root}/axes/lines", "strips", when, points=np.concatenate(strips).astype(np.float32),
                     lengths=np.array([len(s) for s in strips]), colors=np.array(colours, np.uint8))
        self._buffer(f"{root}/axes/labels", "points", when, positions=pos, labels=text)

    def _search(self, f: dict) -> None:
        when = self._times(f["iteration"], f["epoch"], f["search"])
        thresholds, valid = f["thresholds"], f["valid"].astype(bool)
        n_angles, mean = f["n_angles"], f["mean_angle"]
        tested = (n_angles >= f["min_angles"]) & np.isfinite(mean)
        chosen = f["chosen"]
        valid_p = np.where(tested, f["rayleigh_p"], np.nan)
        p_min = float(np.nanmin(valid_p)) if np.isfinite(valid_p).any() else math.nan
        if math.isfinite(p_min):
            self._buffer("split_test/p_min", "scalars", when, scalars=p_min)
        self._buffer("split_test/alpha", "scalars", when, scalars=float(f["alpha"]))
        self._buffer("split_test/valid_candidates", "scalars", when, scalars=float(valid.sum()))
        if chosen >= 0:
            self._buffer("split_test/p_chosen", "scalars", when, scalars=float(f["rayleigh_p"][chosen]))
        # The exact statistics of every candidate (float64, NaN as null), and of the search.
        self._buffer("search/values", "dynamic", when, archetype="gaps.SplitCandidates", threshold=thresholds,
                     n_angles=n_angles.astype(np.int64), rayleigh_p=f["rayleigh_p"], mean_angle=mean,
                     ci_low=f["ci_low"], ci_high=f["ci_high"], valid=valid, norm_left=f["norm_left"],
                     norm_right=f["norm_right"])
        self._buffer("search/info", "dynamic", when, archetype="gaps.SplitSearch", region=np.array([f["region"]]),
                     axis=np.array([f["axis"]]), attempt=np.array([f["attempt"]]), region_rank=np.array([f["region_rank"]]),
                     chosen=np.array([chosen]))
        # The canvas: x = threshold, y = mean angle in [0, pi]; untested/undefined candidates in a strip below 0.
        x0, x1 = (float(thresholds.min()), float(thresholds.max())) if len(thresholds) else (0.0, 1.0)
        canvas = Canvas(padded(x0, x1, 0.05), SEARCH_Y)
        y = np.where(tested, np.nan_to_num(mean), SEARCH_BELOW)
        xy = canvas.xy(np.stack([thresholds, y], axis=1))
        colours = np.where(valid[:, None], np.array(GREEN, np.uint8),
                           np.where(tested[:, None], np.array(RED, np.uint8), np.array(GREY, np.uint8))).astype(np.uint8)
        self._buffer("search/candidates", "points", when, positions=xy, colors=colours, radii=np.full(len(xy), -3.5, np.float32))
        ci = tested & np.isfinite(f["ci_low"]) & np.isfinite(f["ci_high"])
        seg = np.stack([canvas.xy(np.stack([thresholds[ci], f["ci_low"][ci]], 1)),
                        canvas.xy(np.stack([thresholds[ci], f["ci_high"][ci]], 1))], 1).reshape(-1, 2)
        self._buffer("search/confidence_intervals", "strips", when, points=seg, lengths=np.full(int(ci.sum()), 2),
                     colors=colours[ci])
        if chosen >= 0:
            self._buffer("search/chosen", "points", when, positions=canvas.xy(np.array([[thresholds[chosen], mean[chosen]]])),
                         colors=np.array([GOLD], np.uint8), radii=np.array([-7.0], np.float32))
            what = f"chosen s[{f['axis']}] <= {thresholds[chosen]:.4g}, p {f['rayleigh_p'][chosen]:.2g}"
        else:  # an empty row: nothing chosen in this search
            self._buffer("search/chosen", "points", when, positions=np.zeros((0, 2), np.float32),
                         colors=np.zeros((0, 4), np.uint8), radii=np.zeros(0, np.float32))
            what = "none chosen"
        title = [f"search {f['search']}, iteration {f['iteration']}, region {f['region']}: {int(valid.sum())} of {len(valid)} valid",
                 what]
        self._buffer("search/title", "points", when, positions=np.array([[W / 2, -0.13], [W / 2, -0.05]], np.float32),
                     labels=title)
        yt = [(0.0, "0"), (math.pi / 4, "pi/4"), (math.pi / 2, "pi/2"), (3 * math.pi / 4, "3pi/4"), (math.pi, "pi")]
        self._axes_rows("search", when, canvas, f"threshold on s[{f['axis']}]", "", yticks=yt)
        # The angles: of the chosen candidate (per trajectory), or the candidates' mean angles when none is valid.
        angles = f["chosen_angles"] if chosen >= 0 else mean[tested]
        counts, edges = np.histogram(angles[np.isfinite(angles)], bins=ANGLE_BINS, range=(0.0, math.pi))
        hist = Canvas((0.0, math.pi), (0.0, max(1.0, float(counts.max())) * 1.08))
        step = np.stack([np.repeat(edges, 2)[1:-1], np.repeat(counts, 2)], axis=1).astype(np.float64)
        outline = np.concatenate([[[0.0, 0.0]], step, [[math.pi, 0.0]]])
        self._buffer("search_angles/histogram", "strips", when, points=hist.xy(outline), lengths=np.array([len(outline)]),
                     colors=np.array([GOLD if chosen >= 0 else GREY], np.uint8))
        self._buffer("search_angles/counts", "dynamic", when, archetype="gaps.AngleHistogram",
                     counts=counts.astype(np.int64), low=edges[:-1], high=edges[1:])
        what = "angles of the chosen candidate's trajectories" if chosen >= 0 else "mean angles of the candidates (none chosen)"
        self._axes_rows("search_angles", when, hist, what, "count", xticks=[(0.0, "0"), (math.pi / 4, "pi/4"),
                        (math.pi / 2, "pi/2"), (3 * math.pi / 4, "3pi/4"), (math.pi, "pi")])

    def _split(self, f: dict) -> None:
        self._split_at = f["iteration"]
        self.boxes = (f["low"], f["high"])
        self._log_partition(f, f["iteration"], f["new_epoch"])
        self._log("log", rn.text_log(
            f"iteration {f['iteration']}: split region {f['region']} at s[{f['axis']}] <= {f['threshold']:.6g} -> "
            f"{f['n_regions']} regions (new region {f['new_region']}, epoch {f['new_epoch']})", "INFO"))

    def _log_partition(self, f: dict, iteration: int, epoch: int) -> None:
        """The exact partition (node arrays, float64) whenever it changes."""
        self._at(iteration, epoch)
        self._log("partition", rn.values(
            "gaps.Partition", n_regions=f["n_regions"], axis=f["tree_axis"], threshold=f["tree_threshold"],
            left=f["tree_left"], right=f["tree_right"], region=f["tree_region"], low=f["low"].ravel(),
            high=f["high"].ravel()))

    def _finished(self, f: dict) -> None:
        self._flush(self._t, final=True)
        last = max(f["iterations"] - 1, 0)
        self._at(last, f["epoch"])
        reason = f["reason"]
        level = "INFO" if reason == "iterations" else ("WARN" if reason == "interrupted" else "ERROR")
        stopped = f"; expansion stopped: {f['expansion_stopped']}" if f["expansion_stopped"] else ""
        message = f" ({f['message']})" if f["message"] else ""
        final_J = _num(f["final_J"])
        self._log("log", rn.text_log(
            f"run finished ({reason}): {f['iterations']} iterations, {f['n_splits']} splits, batch J (last iteration) "
            f"{final_J:.6g}"
            f"{stopped}{message}", level))
        self._log("run/finished", rn.values(
            "gaps.RunFinished", reason=reason, iterations=f["iterations"], n_splits=f["n_splits"],
            expansion_stopped=f["expansion_stopped"], final_J=np.array([final_J]), final_params=f["final_params"],
            message=f["message"]))

    # -- sending ---------------------------------------------------------------------------------

    def _send_steps(self, t: _Target, entity: str, times: dict[str, np.ndarray], values: np.ndarray,
                    final: bool) -> None:
        """A step series' points (`STEP_SERIES`): which are kept depends only on the values, never on when
        flushes happen (the file's rows are the same whatever `flush_seconds`), except for a live view,
        which also gets the newest point of each flush."""
        last = t.last_step.get(entity)  # ({timeline: time}, value, sent) of the previous flush's last point
        if last is not None:
            times = {k: np.concatenate([[last[0][k]], v]) for k, v in times.items()}
            values = np.concatenate([[last[1]], values])
        if not len(values):
            return
        keep = step_points(values, last is not None, final)
        if last is not None and last[2]:
            keep[0] = False  # sent already
        t.last_step[entity] = ({k: int(v[-1]) for k, v in times.items()}, float(values[-1]), bool(keep[-1]))
        if keep.any():
            t.stream.send_columns(entity, {k: v[keep] for k, v in times.items()}, rn.scalars_column(values[keep]))

    def _flush(self, t: _Target, final: bool = False) -> None:
        if t.held_draw is not None:  # a live target: the newest state view, now
            f, t.held_draw, active = t.held_draw, None, self._t
            self._t = t
            self._draw(f)
            self._t = active
        if t.scalars:
            its = np.array([r[0] for r in t.scalars], np.int64)
            epochs = np.array([r[1] for r in t.scalars], np.int64)
            values = np.array([r[2] for r in t.scalars], np.float64)
            for j, entity in enumerate(SCALARS):
                ok = np.isfinite(values[:, j])  # NaN (e.g. T before its window is full): no row
                if entity in STEP_SERIES:
                    self._send_steps(t, entity, {ITERATION: its[ok], EPOCH: epochs[ok]}, values[ok, j], final or t.live)
                elif ok.any():
                    t.stream.send_columns(entity, {ITERATION: its[ok], EPOCH: epochs[ok]}, rn.scalars_column(values[ok, j]))
            t.scalars = []
        if final or t.live:  # the last point of each step series, where a flush before held it back
            for entity, (times, value, sent) in t.last_step.items():
                if not sent:
                    t.stream.send_columns(entity, {k: np.array([v]) for k, v in times.items()},
                                          rn.scalars_column(np.array([value])))
                    t.last_step[entity] = (times, value, True)
        for entity, rows in t.rows.items():
            self._send(t, entity, rows, final or t.live)
        t.rows = {}
        t.pending = 0
        t.last_flush = time.monotonic()

    def _send(self, t: _Target, entity: str, rows: Rows, final: bool = False) -> None:
        if not rows.times:
            return
        times = np.array(rows.times, np.int64)
        index = {ITERATION: times[:, 0], EPOCH: times[:, 1]}
        if times.shape[1] == 3:
            index[SEARCH] = times[:, 2]
        p = rows.parts
        if rows.kind == "scalars" and entity in STEP_SERIES:
            self._send_steps(t, entity, index, np.array(p["scalars"], np.float64), final)
            rows.times, rows.parts = [], {}
            return
        if rows.kind == "scalars":
            columns = rn.scalars_column(np.array(p["scalars"], np.float64))
        elif rows.kind == "strips":
            columns = rn.strips_column(np.concatenate(p["points"]).reshape(-1, 2), np.concatenate(p["lengths"]),
                                       [len(x) for x in p["lengths"]], np.concatenate(p["colors"]), -1.0)
        elif rows.kind == "points":
            n = [len(x) for x in p["positions"]]
            total = sum(n)
            columns = rn.points_column(
                np.concatenate(p["positions"]).reshape(-1, 2), n,
                np.concatenate(p["colors"]) if "colors" in p else np.tile(np.array([FRAME], np.uint8), (total, 1)),
                np.concatenate(p["radii"]) if "radii" in p else np.zeros(total, np.float32),
                [s for x in p["labels"] for s in x] if "labels" in p else None)
        elif rows.kind == "dynamic":
            names = [k for k in p if k != "archetype"]
            n = [len(x) for x in p[names[0]]]
            columns = rn.values_column(p["archetype"][0], n, **{k: np.concatenate(p[k]) for k in names})
        else:  # boxes
            n = [len(x) for x in p["centers"]]
            columns = rn.boxes_column(np.concatenate(p["centers"]), np.concatenate(p["half_sizes"]), n,
                                      np.concatenate(p["colors"]), [s for x in p["labels"] for s in x], -1.0)
        t.stream.send_columns(entity, index, columns)
        rows.times, rows.parts = [], {}


def _num(x) -> float:
    return float(x)  # "nan", "inf" strings from the frame included


# -- the writer process -------------------------------------------------------------------------

BATCH_SECONDS = 0.05  # the writer lets frames gather this long after a small read: one wake-up per batch


class _PipeFrames:
    """The frames on a pipe, read in blocks of up to 1 MiB. After a read that found little, the
    reader waits `BATCH_SECONDS` before the next: woken per frame (a thousand times a second on
    lqr1d) the writer would spend more CPU on waking than on the frames (the 1 MiB pipe holds seconds)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buffer = bytearray()

    def __iter__(self):
        offset, eof = 0, False
        while True:
            while True:  # every complete frame in the buffer
                if len(self.buffer) - offset < _LENGTHS.size:
                    break
                n_header, n_payload = _LENGTHS.unpack_from(self.buffer, offset)
                end = offset + _LENGTHS.size + n_header + n_payload
                if len(self.buffer) < end:
                    break
                head = offset + _LENGTHS.size
                yield _decode_frame(bytes(self.buffer[head:head + n_header]),
                                    bytes(self.buffer[head + n_header:end]))
                offset = end
            del self.buffer[:offset]
            offset = 0
            if eof:
                return  # (a frame cut short at the end is dropped)
            block = os.read(self.fd, 1 << 20)
            if not block:
                eof = True
                continue
            self.buffer += block
            if len(block) < 1 << 16:
                time.sleep(BATCH_SECONDS)


class _NoPandas:
    """In the writer process only: `import pandas` fails, so pyarrow does without it (nothing here uses it)."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is not needed by the Rerun writer process")
        return None


def serve(fd: int) -> int:
    """The writer process: frames from the pipe `fd` -> the .rrd named by the first ("open") frame.

    Ctrl-C, SIGTERM and SIGHUP may go to the whole process group: the writer ignores them and
    finishes when its input ends (the trainer closes it, or dies), so the file is always written whole.
    """
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # sent to the whole group (a terminal, a batch scheduler) they
        if hasattr(signal, name):  # are the trainer's to handle; this writer finishes when its input ends
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    try:  # a background job: on a busy machine the trainer gets the CPU first, the writer catches up at the end
        os.nice(10)
    except (AttributeError, OSError):
        pass
    if not any(isinstance(f, _NoPandas) for f in sys.meta_path):
        sys.meta_path.insert(0, _NoPandas())  # pyarrow would import pandas (~0.3 s) on its first numpy conversion
    frames = iter(_PipeFrames(fd))
    first = next(frames, None)
    if first is None or first[0] != "open":
        print("rerun writer: no open frame on its input", file=sys.stderr)
        return 2
    o = first[1]
    writer = RrdWriter(o.pop("path"), metadata=o.pop("metadata"), **o)
    try:
        for f in frames:
            writer.frame(*f)
    finally:
        writer.close()
    return 0


if __name__ == "__main__":  # the writer process where it cannot be forked (`rerun_recorder._spawn_writer`)
    os.environ.setdefault("CI", "1")  # no usage analytics from a writer process
    sys.exit(serve(sys.stdin.fileno()))
