"""The Rerun recorder: the view of a run's events, as a Rerun recording (.rrd).

The MCAP file is the record; this is the view of the same events (docs/rerun.md lists every
entity, timeline and the default blueprint). It works without a display and without a
network: it only writes a file (`RecordingStream.save`), whose footer is written by `close()`.

Two properties matter to the rest of the project:

* **One code path.** `gaps train` feeds it the live events; `gaps replay to-rerun` feeds it the
  events read back from an MCAP record. The output depends only on the events (and the run
  metadata passed in), never on wall-clock time: the `log_time` timeline is disabled and the
  recording id is derived from the run's config, so the live .rrd and the converted one hold
  the same data (chunk boundaries may differ; the data does not).
* **Bounded cost.** Per-iteration rows are buffered and sent in columns (`send_columns`) at most
  once per `flush_seconds` and at the end, so an lqr1d iteration (about 1 ms) pays tens of
  microseconds; trajectories are subsampled (`trajectories`, `trajectory_points`) and the view
  is float32 (the MCAP keeps full precision). Split searches and the text log are rare and are
  logged as they come.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import numpy as np

from gaps.events import Event, IterationDone, RunFinished, RunStarted, SplitApplied, SplitSearched
from gaps.partition import Partition

from .mcap_recorder import RecordingExists, git_state, package_versions

APPLICATION_ID = "gaps"
ITERATION, EPOCH, SEARCH = "iteration", "epoch", "search"

# Scalar series buffered per iteration, in this order: entity path -> IterationDone field.
ITERATION_SCALARS = (
    ("metrics/J", "J"),
    ("metrics/J_stderr", "J_stderr"),
    ("metrics/grad_norm", "grad_norm"),
    ("metrics/step_size", "step_size"),
    ("metrics/convergence_statistic", "convergence_statistic"),
    ("size/regions", None),
    ("size/parameters", None),
)
SERIES_NAMES = {
    "metrics/J": "J (batch mean discounted return)",
    "metrics/J_stderr": "standard error of J",
    "metrics/grad_norm": "|mean gradient|",
    "metrics/step_size": "step size",
    "metrics/convergence_statistic": "convergence statistic",
    "size/regions": "regions",
    "size/parameters": "parameters",
    "split_test/p_min": "smallest Rayleigh p of a search",
    "split_test/p_chosen": "Rayleigh p of the chosen split",
    "split_test/alpha": "alpha",
    "split_test/valid_candidates": "valid candidates of a search",
}
VALID, INVALID, UNTESTED, CHOSEN = (40, 170, 60, 255), (220, 80, 40, 255), (150, 150, 150, 255), (255, 200, 0, 255)
ANGLE_BINS = 18
POINT_SERIES = ("split_test/p_min", "split_test/p_chosen", "split_test/valid_candidates")  # one value per search
RUN_KEYS = ("command_line", "git_commit", "git_dirty")  # of the `gaps.run` metadata, shown as properties
MAX_LABELED_REGIONS = 64


def rerun_path_for(mcap_path: str | os.PathLike) -> Path:
    """PATH.mcap -> PATH.rrd (the view written next to the record)."""
    return Path(mcap_path).with_suffix(".rrd")


def live_metadata(command_line: list[str] | None = None) -> dict[str, dict[str, str]]:
    """The run metadata of a live run, as the MCAP recorder writes it (gaps.run minus config, gaps.versions)."""
    return {
        "gaps.run": {"command_line": " ".join(sys.argv if command_line is None else command_line), **git_state()},
        "gaps.versions": package_versions(),
    }


def _diverging_lut(n: int = 257) -> np.ndarray:
    t = np.linspace(-1.0, 1.0, n)[:, None]
    grey, blue, red = np.array([221.0, 221, 221]), np.array([59.0, 76, 192]), np.array([180.0, 4, 38])
    rgb = np.where(t < 0, grey + np.abs(t) * (blue - grey), grey + t * (red - grey))
    return np.concatenate([rgb.round(), np.full((n, 1), 255.0)], axis=1).astype(np.uint8)


_LUT = _diverging_lut()


def diverging_colors(values: np.ndarray) -> np.ndarray:
    """RGBA uint8 per value: blue (negative) - grey (0) - red (positive), scaled by max |value|."""
    v = np.asarray(values, dtype=np.float64)
    v = np.where(np.isfinite(v), v, 0.0)
    scale = np.abs(v).max(initial=0.0)
    if scale <= 0:
        return _LUT[np.full(len(v), len(_LUT) // 2)]
    return _LUT[np.rint((v / scale + 1.0) * (len(_LUT) // 2)).astype(np.int64)]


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


class RerunRecorder:
    """A `gaps.events.Recorder` writing the Rerun view of a run to `path` (.rrd).

    trajectories: how many trajectories of each batch are drawn (evenly spaced indices; 0: none);
    trajectory_every: draw them every this many drawn iterations; trajectory_points: at most this
    many points per trajectory (an even stride over time); view_every: the state view (regions,
    policy curve, trajectories) is drawn every this many iterations, at every split and at the
    last iteration (the scalar series have every iteration); projection: the two state axes of the
    partition view when the state has more than two dimensions; metadata: the run's metadata
    records as in the MCAP file (`gaps.run`, `gaps.versions`; default: this process's, see
    `live_metadata`, with `command_line` as given to the MCAP recorder), shown as recording
    properties and hashed into the recording id. Buffered per-iteration rows are sent every
    `flush_seconds` of wall-clock time (None: never by time), every `flush_iterations`
    iterations, before every split search and at the end; with flush_seconds=None the chunking,
    too, depends only on the events, and `rerun rrd compare --unordered` accepts a live and a converted file.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        force: bool = False,
        trajectories: int = 10,
        trajectory_every: int = 1,
        trajectory_points: int = 256,
        view_every: int = 10,
        projection: tuple[int, int] = (0, 1),
        metadata: dict[str, dict[str, str]] | None = None,
        command_line: list[str] | None = None,
        flush_seconds: float | None = 1.0,
        flush_iterations: int = 1000,
        recording_id: str | None = None,
    ) -> None:
        if trajectories < 0 or trajectory_every < 1 or trajectory_points < 2 or view_every < 1:
            raise ValueError("trajectories must be >= 0, trajectory_every >= 1, trajectory_points >= 2, view_every >= 1")
        if len(projection) != 2 or projection[0] == projection[1] or min(projection) < 0:
            raise ValueError(f"projection must be two different state axes; got {projection}")
        self.path = Path(path)
        if self.path.exists() and not force:
            raise RecordingExists(f"{self.path} exists; refusing to overwrite it (use --force)")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"directory {self.path.parent} does not exist")
        self.trajectories = trajectories
        self.trajectory_every = trajectory_every
        self.trajectory_points = trajectory_points
        self.view_every = view_every
        self.projection = tuple(int(a) for a in projection)
        self.metadata = metadata if metadata is not None else live_metadata(command_line)
        self.flush_seconds = math.inf if flush_seconds is None else flush_seconds
        self.flush_iterations = flush_iterations
        self.recording_id = recording_id
        self._rec = None
        self._closed = False
        self._started: RunStarted | None = None
        self._last_epoch = 0
        self._traj_key = None
        self._unviewed = None
        self._search = 0  # global counter of split searches (the `search` timeline)
        self._searches_this_iteration = 0
        self._split: SplitApplied | None = None
        self.iterations_written = 0

    # -- set-up ------------------------------------------------------------------------------

    def _open(self, e: RunStarted) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self._rr = rr
        c = e.config
        config_json = json.dumps(c.to_dict(), sort_keys=True)
        meta = self.metadata
        run_meta = {k: meta.get("gaps.run", {}).get(k, "") for k in RUN_KEYS}
        versions = dict(meta.get("gaps.versions", {}))
        rid = self.recording_id or str(
            uuid.uuid5(uuid.NAMESPACE_URL, "gaps-run:" + json.dumps([config_json, run_meta, versions], sort_keys=True))
        )
        self._dS, self._dA = e.state_dim, e.action_dim
        self._iterations = c.iterations
        if self._dS > 2 and max(self.projection) >= self._dS:
            raise ValueError(f"projection {self.projection} outside the {self._dS} state axes")
        self._axes = [0] if self._dS == 1 else (list(self.projection) if self._dS > 2 else [0, 1])
        self._piecewise = e.policy_kind == "piecewise"
        self._family = e.base_family
        self._partition: Partition | None = e.partition
        self._boxes = e.partition.boxes() if e.partition is not None else None
        self._lo = np.full(len(self._axes), np.inf, dtype=np.float32)
        self._hi = np.full(len(self._axes), -np.inf, dtype=np.float32)
        self._buffer_clear()
        self._last_flush = time.monotonic()

        # One chunk per log call: the rare direct logs (searches, splits, text) never merge by wall-clock ticks,
        # so chunking depends only on the events (and on flush_seconds for the buffered series).
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid, send_properties=False,
                                 batcher_config=rr.ChunkBatcherConfig(flush_num_rows=1))
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(self.path, default_blueprint=self._blueprint(rrb, e))
        self._rec = rec
        rec.send_recording_name(f"{c.env} {c.algo} seed {c.seed}")
        rec.send_property("run", _values(rr, "gaps.Run", 
            env=e.env_name, algo=c.algo, seed=c.seed, state_dim=e.state_dim, action_dim=e.action_dim,
            discrete_actions=e.discrete_actions, policy_kind=e.policy_kind, base_family=e.base_family,
            params_per_region=e.params_per_region, **{k: str(v) for k, v in run_meta.items()},
        ))
        # JSON text per setting: a setting's type never changes between runs (None is "null").
        rec.send_property("config", _values(rr, "gaps.Config", **{k: json.dumps(v) for k, v in c.to_dict().items()}))
        rec.send_property("split_test", _values(rr, "gaps.SplitTest", **asdict(e.split_test)))
        if versions:
            rec.send_property("versions", _values(rr, "gaps.Versions", **{k.replace("-", "_"): str(v) for k, v in versions.items()}))

        # Static: series styles, the y-up flip of the 2-D plots, the run description.
        for entity, name in SERIES_NAMES.items():
            if entity not in POINT_SERIES:
                rec.log(entity, rr.SeriesLines(names=name), static=True)
        rec.log("split_test/p_min", rr.SeriesPoints(names=SERIES_NAMES["split_test/p_min"], marker_sizes=3.0), static=True)
        rec.log("split_test/p_chosen", rr.SeriesPoints(names=SERIES_NAMES["split_test/p_chosen"], marker_sizes=5.0), static=True)
        rec.log("split_test/valid_candidates", rr.SeriesPoints(names=SERIES_NAMES["split_test/valid_candidates"], marker_sizes=3.0), static=True)
        for root in ("state", "trajectories", "search"):
            # Rerun's 2-D views draw y downwards; every plot entity hangs under a flipped node.
            rec.log(f"{root}/plot", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("run/description", rr.TextDocument(self._description(e, run_meta, versions), media_type="text/markdown"),
                static=True)
        self._at(0, 0)
        rec.log("log", rr.TextLog(
            f"run started: {c.algo} on {e.env_name} (dS={e.state_dim}, dA={e.action_dim}), N={c.batch}, H={c.horizon}, "
            f"{c.iterations} iterations, seed {c.seed}", level="INFO"))
        if e.partition is not None:
            self._log_partition_tree(e.partition, 0, 0)

    def _blueprint(self, rrb, e: RunStarted):
        series = rrb.Vertical(
            rrb.TimeSeriesView(origin="metrics/J", name="Return J"),
            rrb.TimeSeriesView(origin="metrics/grad_norm", name="Gradient norm"),
            rrb.TimeSeriesView(origin="metrics/step_size", name="Step size"),
            rrb.TimeSeriesView(origin="size", name="Regions and parameters"),
            rrb.TimeSeriesView(origin="split_test", contents=["split_test/p_min", "split_test/p_chosen", "split_test/alpha"],
                               name="Split test: Rayleigh p-values and alpha"),
            rrb.TimeSeriesView(origin="split_test/valid_candidates", name="Valid candidates per search"),
        )
        state_name = {1: "Policy: action mean over the state (x: s, y: mean action)",
                      2: "Partition (x: s[0], y: s[1]; colour: action mean)"}.get(
            e.state_dim, f"Partition projected on s[{self.projection[0]}], s[{self.projection[1]}] (colour: action mean)")
        middle = [rrb.Spatial2DView(origin="state", name=state_name)]
        if e.state_dim == 1:
            middle.append(rrb.Spatial2DView(origin="trajectories", name="Trajectories (x: step t, y: state)"))
        search = rrb.Vertical(
            rrb.Spatial2DView(origin="search", name="Split search: candidates (x: threshold, y: mean angle; green valid)"),
            rrb.BarChartView(origin="search/angles", name="Angles of the chosen candidate"),
            rrb.TextLogView(origin="log", name="Log"),
            rrb.TextDocumentView(origin="run", name="Run"),
        )
        return rrb.Blueprint(
            rrb.Horizontal(series, rrb.Vertical(*middle), search, column_shares=[1, 2, 1.3]),
            rrb.TimePanel(timeline=ITERATION),
            collapse_panels=False,
        )

    @staticmethod
    def _description(e: RunStarted, run_meta: dict, versions: dict) -> str:
        c = e.config
        lines = [f"# {c.algo} on {e.env_name}, seed {c.seed}", "",
                 f"dS = {e.state_dim}, dA = {e.action_dim}, policy {e.policy_kind} ({e.base_family})", "",
                 "| setting | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in c.to_dict().items()]
        if run_meta:
            lines += ["", "| run | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in run_meta.items()]
        if versions:
            lines += ["", "| package | version |", "|---|---|"] + [f"| {k} | {v} |" for k, v in versions.items()]
        return "\n".join(lines)

    def _at(self, iteration: int, epoch: int, search: int | None = None) -> None:
        rec = self._rec
        rec.reset_time()
        rec.set_time(ITERATION, sequence=int(iteration))
        rec.set_time(EPOCH, sequence=int(epoch))
        if search is not None:
            rec.set_time(SEARCH, sequence=int(search))

    # -- Recorder protocol -------------------------------------------------------------------

    def record(self, event: Event) -> None:
        if self._closed:
            return
        if isinstance(event, RunStarted):
            self._started = event
            self._open(event)
        elif self._rec is None:
            return
        elif isinstance(event, IterationDone):
            self._iteration_done(event)
        elif isinstance(event, SplitSearched):
            self._split_searched(event)
        elif isinstance(event, SplitApplied):
            self._split_applied(event)
        elif isinstance(event, RunFinished):
            self._run_finished(event)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._rec is not None:
            self._flush()
            self._rec.flush()
            self._rec.disconnect()  # writes the footer
            self._rec = None

    # -- per iteration -----------------------------------------------------------------------

    def _buffer_clear(self) -> None:
        self._b_iter: list[int] = []
        self._b_view_iter: list[int] = []
        self._b_view_epoch: list[int] = []
        self._b_search: dict[str, list[tuple[int, int, int, float]]] = {}
        self._b_epoch: list[int] = []
        self._b_scalars: list[tuple] = []
        self._b_boxes: list[tuple] = []  # (centers, half_sizes, colors, labels) per iteration
        self._b_policy: list[tuple[np.ndarray, list[int]]] = []  # 1-D: step curves (points, strip lengths)
        self._b_traj: list[tuple[int, int, np.ndarray, list[int]]] = []  # (iteration, epoch, points, lengths)

    def _iteration_done(self, e: IterationDone) -> None:
        k = e.iteration
        split = self._split
        self._split = None
        epoch_after = split.new_epoch if split is not None else e.epoch
        self._last_epoch = epoch_after
        self._b_iter.append(k)
        self._b_epoch.append(epoch_after)
        self._b_scalars.append((e.J, e.J_stderr, e.grad_norm, e.step_size, e.convergence_statistic,
                                float(e.n_regions_after), float(len(e.params_after))))
        b = e.batch  # None where the record kept no samples (--record-batches)
        states = None if b is None else b.states if b.states.dtype == np.float32 else b.states.astype(np.float32)
        axes = self._axes
        visited = np.zeros((0, len(axes))) if b is None else (
            states[:, :-1][b.alive][:, axes] if not b.alive.all() else states[:, :-1, axes].reshape(-1, len(axes)))
        if len(visited):
            self._lo = np.minimum(self._lo, visited.min(axis=0))
            self._hi = np.maximum(self._hi, visited.max(axis=0))
        if k % self.view_every == 0 or split is not None or k + 1 == self._iterations:
            self._view(k, epoch_after, e, states)
            self._unviewed = None
        else:
            self._unviewed = (k, epoch_after, e, states)  # drawn at the end if it turns out to be the last
        if self._searches_this_iteration and split is None:
            self._at(k, e.epoch)
            self._rec.log("log", self._rr.TextLog(
                f"iteration {k}: expansion attempt found no valid split ({self._searches_this_iteration} searches)",
                level="WARN"))
        self._searches_this_iteration = 0
        self.iterations_written += 1
        if len(self._b_iter) >= self.flush_iterations or time.monotonic() - self._last_flush >= self.flush_seconds:
            self._flush()

    def _view(self, k: int, epoch: int, e: IterationDone, states: np.ndarray) -> None:
        self._b_view_iter.append(k)
        self._b_view_epoch.append(epoch)
        self._view_policy(e.params_after)
        if self.trajectories and k % self.trajectory_every == 0 and states is not None:
            self._view_trajectories(k, epoch, states, e.batch.alive)

    def _range(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._lo.astype(np.float64), self._hi.astype(np.float64)
        bad = ~(np.isfinite(lo) & np.isfinite(hi))
        lo, hi = np.where(bad, -1.0, lo), np.where(bad, 1.0, hi)
        flat = hi - lo <= 0
        return np.where(flat, lo - 0.5, lo), np.where(flat, hi + 0.5, hi)

    def _view_policy(self, params: np.ndarray) -> None:
        """Regions clipped to the visited range, coloured by action mean (buffered)."""
        lo, hi = self._range()
        if self._piecewise:
            low, high = self._boxes
            m = len(low)
            values = region_values(params, self._family, m)
            blo, bhi = clipped_boxes(low[:, self._axes], high[:, self._axes], lo, hi)
        else:
            m = 1
            K = np.asarray(params, dtype=np.float64).reshape(self._dA, self._dS)
            blo, bhi = lo[None, :], hi[None, :]
            values = (K @ np.zeros(self._dS))[None, :] if self._dS > 1 else None
        labels = None
        if self._dS == 1:
            if self._piecewise:
                order = np.argsort(blo[:, 0], kind="stable")
                x = np.stack([blo[order, 0], bhi[order, 0]], axis=1).ravel()
                y = np.repeat(values[order], 2, axis=0)  # (2M, C)
            else:
                x = np.array([lo[0], hi[0]])
                y = np.outer(x, K[:, 0])  # a = K s along the axis
                values = y.mean(axis=0, keepdims=True)
            n_curves = y.shape[1]
            pts = np.stack([np.tile(x, n_curves), y.T.ravel()], axis=1)
            self._b_policy.append((pts.astype(np.float32), [len(x)] * n_curves))
            ymin, ymax = float(y.min()), float(y.max())
            pad = 0.05 * (ymax - ymin) if ymax > ymin else 0.5
            y0, y1 = ymin - pad, ymax + pad
            centers = np.stack([(blo[:, 0] + bhi[:, 0]) / 2, np.full(m, (y0 + y1) / 2)], axis=1)
            half = np.stack([(bhi[:, 0] - blo[:, 0]) / 2, np.full(m, (y1 - y0) / 2)], axis=1)
        else:
            centers, half = (blo + bhi) / 2, (bhi - blo) / 2
        colour_by = values[:, 0] if values is not None else np.zeros(m)
        if m <= MAX_LABELED_REGIONS:
            labels = [f"r{i}: {v:.3g}" for i, v in enumerate(colour_by)] if self._piecewise else ["linear policy"]
        self._b_boxes.append((centers.astype(np.float32), half.astype(np.float32), diverging_colors(colour_by), labels))

    def _view_trajectories(self, k: int, epoch: int, states: np.ndarray, alive: np.ndarray) -> None:
        n, t1 = states.shape[0], states.shape[1]
        key = (n, t1)
        if self._traj_key != key:  # which trajectories and time steps: fixed for a batch shape
            count = min(self.trajectories, n)
            rows = np.unique(np.linspace(0, n - 1, count).round().astype(np.int64))
            t = np.arange(0, t1, max(1, math.ceil(t1 / self.trajectory_points)))
            if t[-1] != t1 - 1:
                t = np.append(t, t1 - 1)
            self._traj_key, self._traj_rows, self._traj_t = key, rows, t
        rows, t = self._traj_rows, self._traj_t
        if alive[rows].all():  # no episode ended early: one gather for all strips
            sub = states[rows[:, None], t[None, :]]  # (R, T, dS)
            if self._dS == 1:
                pts = np.stack([np.broadcast_to(t.astype(np.float32), sub.shape[:2]), sub[..., 0]], axis=2)
            else:
                pts = sub[..., self._axes]
            self._b_traj.append((k, epoch, pts.reshape(-1, 2).astype(np.float32, copy=False), [len(t)] * len(rows)))
            return
        parts, lengths = [], []
        for i in rows:
            t_end = int(alive[i].sum()) + 1  # states visited, the final one included
            ti = t[t < t_end]
            if ti[-1] != t_end - 1:
                ti = np.append(ti, t_end - 1)
            if self._dS == 1:
                parts.append(np.stack([ti.astype(np.float32), states[i, ti, 0]], axis=1))
            else:
                parts.append(states[i][ti][:, self._axes])
            lengths.append(len(ti))
        self._b_traj.append((k, epoch, np.concatenate(parts).astype(np.float32, copy=False), lengths))

    def _flush(self) -> None:
        if not self._b_iter and not self._b_search:
            self._last_flush = time.monotonic()
            return
        rr = self._rr
        rec = self._rec
        its = np.asarray(self._b_iter, dtype=np.int64)
        index = [rr.TimeColumn(ITERATION, sequence=its), rr.TimeColumn(EPOCH, sequence=np.asarray(self._b_epoch))]
        scalars = np.asarray(self._b_scalars, dtype=np.float64)
        epochs = np.asarray(self._b_epoch, dtype=np.int64)
        for j, (entity, _) in enumerate(ITERATION_SCALARS):
            finite = np.isfinite(scalars[:, j])  # NaN (e.g. the convergence statistic before its window is full): no row
            if not finite.any():
                continue
            idx = index if finite.all() else [rr.TimeColumn(ITERATION, sequence=its[finite]),
                                              rr.TimeColumn(EPOCH, sequence=epochs[finite])]
            rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=scalars[finite, j]))
        for entity, rows_ in self._b_search.items():
            a = np.asarray(rows_)
            rec.send_columns(entity, indexes=[rr.TimeColumn(ITERATION, sequence=a[:, 0].astype(np.int64)),
                                              rr.TimeColumn(EPOCH, sequence=a[:, 1].astype(np.int64)),
                                              rr.TimeColumn(SEARCH, sequence=a[:, 2].astype(np.int64))],
                             columns=rr.Scalars.columns(scalars=a[:, 3]))
        if not self._b_boxes:
            self._buffer_clear()
            self._last_flush = time.monotonic()
            return
        centers = np.concatenate([b[0] for b in self._b_boxes])
        half = np.concatenate([b[1] for b in self._b_boxes])
        colors = np.concatenate([b[2] for b in self._b_boxes])
        kwargs = {}
        if all(b[3] is not None for b in self._b_boxes):
            import pyarrow as pa

            kwargs["labels"] = pa.array([s for b in self._b_boxes for s in b[3]], type=pa.utf8())
        cols = rr.Boxes2D.columns(centers=centers, half_sizes=half, colors=colors, **kwargs)
        v_index = [rr.TimeColumn(ITERATION, sequence=np.asarray(self._b_view_iter, dtype=np.int64)),
                   rr.TimeColumn(EPOCH, sequence=np.asarray(self._b_view_epoch, dtype=np.int64))]
        rec.send_columns("state/plot/regions", indexes=v_index, columns=cols.partition([len(b[0]) for b in self._b_boxes]))
        if self._b_policy:
            pts = np.concatenate([p for p, _ in self._b_policy])
            lengths = [n for _, ls in self._b_policy for n in ls]
            strips = _strips_array(rr, pts, lengths)
            n_curves = len(self._b_policy[0][1])
            # Saturated colours that read on both the light and the dark viewer theme.
            palette = np.array([[255, 140, 0, 255], [0, 170, 120, 255], [0, 140, 255, 255], [200, 60, 220, 255]], np.uint8)
            colors = np.tile(palette[np.arange(n_curves) % len(palette)], (len(self._b_policy), 1))
            cols = rr.LineStrips2D.columns(strips=strips, colors=colors, radii=np.full(len(lengths), -1.5, np.float32))
            rec.send_columns("state/plot/policy", indexes=v_index, columns=cols.partition([len(ls) for _, ls in self._b_policy]))
        if self._b_traj:
            t_index = [rr.TimeColumn(ITERATION, sequence=[t[0] for t in self._b_traj]),
                       rr.TimeColumn(EPOCH, sequence=[t[1] for t in self._b_traj])]
            pts = np.concatenate([t[2] for t in self._b_traj])
            lengths = [n for t in self._b_traj for n in t[3]]
            cols = rr.LineStrips2D.columns(strips=_strips_array(rr, pts, lengths),
                                           colors=np.tile(np.array([[120, 160, 200, 160]], np.uint8), (len(lengths), 1)),
                                           radii=np.full(len(lengths), -1.0, np.float32))
            entity = "trajectories/plot/states" if self._dS == 1 else "state/plot/trajectories"
            rec.send_columns(entity, indexes=t_index, columns=cols.partition([len(t[3]) for t in self._b_traj]))
        self._buffer_clear()
        self._last_flush = time.monotonic()

    # -- splits ------------------------------------------------------------------------------

    def _log_partition_tree(self, p: Partition, iteration: int, epoch: int) -> None:
        """The exact partition (node arrays, float64) whenever it changes."""
        self._at(iteration, epoch)
        low, high = p.boxes()
        self._rec.log("partition", _values(self._rr, "gaps.Partition", 
            n_regions=p.n_regions, axis=p.axis, threshold=_nan_null(p.threshold), left=p.left, right=p.right,
            region=p.region, low=low.ravel(), high=high.ravel(),
        ))

    def _split_searched(self, e: SplitSearched) -> None:
        rr, rec, r = self._rr, self._rec, e.result
        self._at(e.iteration, e.epoch, self._search)
        self._search += 1
        self._searches_this_iteration += 1
        t = r.test
        tested = t.n_angles >= e.settings.min_angles
        mean = np.where(np.isnan(t.mean_angle), 0.0, t.mean_angle)
        colors = np.where(t.valid[:, None], np.array(VALID, np.uint8),
                          np.where(tested[:, None], np.array(INVALID, np.uint8), np.array(UNTESTED, np.uint8))).astype(np.uint8)
        pts = np.stack([r.thresholds, mean], axis=1).astype(np.float32)
        rec.log("search/plot/candidates", rr.Points2D(pts, colors=colors, radii=-4.0),
                _values(rr, "gaps.SplitCandidates", threshold=r.thresholds, n_angles=t.n_angles, rayleigh_p=_nan_null(t.rayleigh_p),
                             mean_angle=_nan_null(t.mean_angle), ci_low=_nan_null(t.ci_low),
                             ci_high=_nan_null(t.ci_high), valid=t.valid,
                             norm_left=r.norm_left, norm_right=r.norm_right,
                             region=r.region, axis=r.axis, attempt=e.attempt, region_rank=e.region_rank))
        ci = np.isfinite(t.ci_low) & np.isfinite(t.ci_high)
        if ci.any():
            seg = np.stack([np.stack([r.thresholds[ci], t.ci_low[ci]], 1), np.stack([r.thresholds[ci], t.ci_high[ci]], 1)], 1)
            rec.log("search/plot/confidence_intervals", rr.LineStrips2D(seg.astype(np.float32), colors=colors[ci], radii=-1.0))
        else:
            rec.log("search/plot/confidence_intervals", rr.Clear(recursive=False))
        x0, x1 = (float(np.nanmin(r.thresholds)), float(np.nanmax(r.thresholds))) if len(r.thresholds) else (0.0, 1.0)
        rec.log("search/plot/half_pi", rr.LineStrips2D([[[x0, math.pi / 2], [x1, math.pi / 2]]], colors=[[200, 200, 200, 255]],
                                                         radii=-0.5, labels=["pi/2: valid above (CI inside (pi/2, pi])"]))
        valid_p = np.where(tested, t.rayleigh_p, np.nan)
        p_min = float(np.nanmin(valid_p)) if np.isfinite(valid_p).any() else float("nan")
        when = (e.iteration, e.epoch, self._search - 1)
        if math.isfinite(p_min):
            self._b_search.setdefault("split_test/p_min", []).append((*when, p_min))
        self._b_search.setdefault("split_test/alpha", []).append((*when, e.settings.alpha))
        self._b_search.setdefault("split_test/valid_candidates", []).append((*when, float(t.valid.sum())))
        if r.found:
            c = r.chosen
            self._b_search.setdefault("split_test/p_chosen", []).append((*when, float(t.rayleigh_p[c])))
            rec.log("search/plot/chosen", rr.Points2D([[r.thresholds[c], mean[c]]], colors=[CHOSEN], radii=-8.0,
                                                      labels=[f"chosen: s[{r.axis}] <= {r.thresholds[c]:.4g}"]))
            angles = r.chosen_angles[np.isfinite(r.chosen_angles)]
            counts, edges = np.histogram(angles, bins=ANGLE_BINS, range=(0.0, math.pi))
            rec.log("search/angles", rr.BarChart(counts.astype(np.float64), abscissa=((edges[:-1] + edges[1:]) / 2),
                                                 widths=np.diff(edges).astype(np.float32), color=CHOSEN))
        else:
            rec.log("search/plot/chosen", rr.Clear(recursive=False))
            rec.log("search/angles", rr.Clear(recursive=False))

    def _split_applied(self, e: SplitApplied) -> None:
        self._split = e
        self._partition = e.partition
        self._boxes = e.partition.boxes()
        self._log_partition_tree(e.partition, e.iteration, e.new_epoch)
        self._rec.log("log", self._rr.TextLog(
            f"iteration {e.iteration}: split region {e.region} at s[{e.axis}] <= {e.threshold:.6g} -> "
            f"{e.partition.n_regions} regions (new region {e.new_region}, epoch {e.new_epoch})", level="INFO"))

    def _run_finished(self, e: RunFinished) -> None:
        if self._unviewed is not None:  # the run stopped early: draw its last iteration
            self._view(*self._unviewed)
            self._unviewed = None
        self._flush()
        last = max(e.iterations - 1, 0)
        self._at(last, self._last_epoch)
        level = "INFO" if e.reason == "iterations" else ("WARN" if e.reason == "interrupted" else "ERROR")
        stopped = f"; expansion stopped: {e.expansion_stopped}" if e.expansion_stopped else ""
        message = f" ({e.message})" if e.message else ""
        self._rec.log("log", self._rr.TextLog(
            f"run finished ({e.reason}): {e.iterations} iterations, {e.n_splits} splits, final J {e.final_J:.6g}"
            f"{stopped}{message}", level=level))
        self._rec.log("run/finished", _values(self._rr, "gaps.RunFinished", 
            reason=e.reason, iterations=e.iterations, n_splits=e.n_splits, expansion_stopped=e.expansion_stopped,
            final_J=_nan_null(np.array([e.final_J])), final_params=e.final_params, message=e.message))


def _values(rr, archetype: str, **components):
    """Named values under a gaps archetype: their types never collide with another archetype's same-named values."""
    return rr.DynamicArchetype(archetype, components=components)


def _nan_null(x: np.ndarray):
    """A float64 arrow array with NaN as null (`rerun rrd compare` counts NaN != NaN; null == null)."""
    import pyarrow as pa

    x = np.asarray(x, dtype=np.float64)
    nan = np.isnan(x)
    return pa.array(np.where(nan, 0.0, x), type=pa.float64(), mask=nan)  # 0 under the mask: buffers compare equal


def _strips_array(rr, points: np.ndarray, lengths: list[int]):
    """LineStrip2D arrow array from concatenated points and per-strip lengths (no per-strip Python work)."""
    import pyarrow as pa

    dt = rr.components.LineStrip2DBatch._ARROW_DATATYPE
    flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).ravel(), type=pa.float32())
    inner = pa.FixedSizeListArray.from_arrays(flat, type=dt.value_type)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=dt)
