"""The Rerun recorder: the view of a run's events, as a Rerun recording (.rrd).

The MCAP file is the record; this is the view of the same events (docs/rerun.md lists every
entity, timeline and the default blueprint). It works without a display and without a
network: it only writes a file.

The work is split in two stages, and every .rrd goes through both:

1. `ViewFrames` (here; numpy only) turns events into *frames*: small dicts of numbers and
   arrays holding exactly what the view draws (scalars per iteration; the policy, the visited
   range and subsampled trajectories at drawn iterations; split searches; splits).
2. `recorders.rerun_rrd.RrdWriter` turns frames into Rerun data (columns sent in bulk with
   `send_columns`), with the default blueprint, and writes the file.

`gaps train` runs stage 1 in the training process and stage 2 in a child process fed through a
pipe (`background=True`): a fork of the trainer on Linux (no interpreter to start, numpy already
loaded), else `python -m recorders.rerun_rrd`, so that building the Rerun data runs on the other
core instead of delaying training. Either can also stream the view to a live viewer (`live=`).
`gaps replay to-rerun` feeds the events read back from an MCAP record to the same two stages
in one process. The output depends only on the events and the run metadata, never on
wall-clock time (no `log_time`; the recording id is derived from the config and metadata).

Frames are sent as a JSON header plus raw array bytes (`write_frame` / `read_frame`): no
pickle, nothing is evaluated on the receiving side.
"""

from __future__ import annotations

import gc
import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from gaps.events import Event, IterationDone, RunFinished, RunStarted, SplitApplied, SplitSearched
from gaps.partition import Partition

from gaps.envs import make_env
from gaps.lqr_exact import best_linear_policy

from .mcap_recorder import RecordingExists, git_state, package_versions
from .rerun_rrd import RrdWriter, clipped_boxes, region_values, serve, write_frame

__all__ = ["RerunRecorder", "ViewFrames", "RecordingExists", "clipped_boxes", "live_metadata", "region_values",
           "rerun_path_for"]  # clipped_boxes and region_values live with the writer that draws with them


def rerun_path_for(mcap_path: str | os.PathLike) -> Path:
    """PATH.mcap -> PATH.rrd (the view written next to the record)."""
    return Path(mcap_path).with_suffix(".rrd")


def live_metadata(command_line: list[str] | None = None) -> dict[str, dict[str, str]]:
    """The run metadata of a live run, as the MCAP recorder writes it (gaps.run minus config, gaps.versions)."""
    return {
        "gaps.run": {"command_line": " ".join(sys.argv if command_line is None else command_line), **git_state()},
        "gaps.versions": package_versions(),
    }


# -- stage 1: events -> frames ------------------------------------------------------------------

class ViewFrames:
    """Events -> the frames the view draws (see the module docstring); `emit(kind, fields)` receives them.

    The state view (policy, partition, trajectories) is drawn every `view_every` iterations, at
    every split and at the last iteration; the scalar series have every iteration.
    """

    def __init__(self, emit, *, trajectories: int = 10, trajectory_every: int = 1, trajectory_points: int = 256,
                 view_every: int = 10, projection: tuple[int, int] = (0, 1)) -> None:
        self.emit = emit
        self.trajectories, self.trajectory_every = trajectories, trajectory_every
        self.trajectory_points, self.view_every = trajectory_points, view_every
        self.projection = tuple(int(a) for a in projection)
        self._traj_key = None
        self._split: SplitApplied | None = None
        self._unviewed: dict | None = None
        self._search = 0
        self._searches_this_iteration = 0
        self._last_epoch = 0

    def record(self, event: Event) -> None:
        if isinstance(event, RunStarted):
            self._started(event)
        elif isinstance(event, IterationDone):
            self._iteration(event)
        elif isinstance(event, SplitSearched):
            self._searched(event)
        elif isinstance(event, SplitApplied):
            self._split = event
            self._partition = event.partition
            self._boxes = event.partition.boxes()
            self.emit("split", dict(iteration=event.iteration, new_epoch=event.new_epoch, region=event.region,
                                    new_region=event.new_region, axis=event.axis, threshold=float(event.threshold),
                                    **_partition_fields(event.partition, self._boxes)))
        elif isinstance(event, RunFinished):
            if self._unviewed is not None:  # the run stopped early: its last iteration is drawn
                self._draw(*self._unviewed)
                self._unviewed = None
            self.emit("finished", dict(reason=event.reason, iterations=event.iterations, n_splits=event.n_splits,
                                       expansion_stopped=event.expansion_stopped, final_J=_json_float(event.final_J),
                                       final_params=np.asarray(event.final_params, np.float64), message=event.message,
                                       epoch=self._last_epoch))

    def _started(self, e: RunStarted) -> None:
        dS = e.state_dim
        if dS > 2 and max(self.projection) >= dS:
            raise ValueError(f"projection {self.projection} outside the {dS} state axes")
        self._axes = np.array([0] if dS == 1 else (list(self.projection) if dS > 2 else [0, 1]))
        self._iterations = e.config.iterations
        self._partition: Partition | None = e.partition
        self._boxes = e.partition.boxes() if e.partition is not None else None
        self._lo = np.full(len(self._axes), np.inf)
        self._hi = np.full(len(self._axes), -np.inf)
        fields = dict(config=e.config.to_dict(), env_name=e.env_name, state_dim=dS, action_dim=e.action_dim,
                      discrete_actions=e.discrete_actions, policy_kind=e.policy_kind, base_family=e.base_family,
                      params_per_region=e.params_per_region, split_test=_plain(vars(e.split_test)), axes=self._axes.tolist(),
                      J_star=_j_star(e.config))
        if e.partition is not None:
            fields.update(_partition_fields(e.partition, self._boxes))
        self.emit("start", fields)

    def _iteration(self, e: IterationDone) -> None:
        k, split = e.iteration, self._split
        self._split = None
        epoch_after = split.new_epoch if split is not None else e.epoch
        self._last_epoch = epoch_after
        b = e.batch  # None where the record kept no samples (--record-batches): no range, no trajectories
        if b is not None:
            visited = b.states[:, :-1][b.alive] if not b.alive.all() else b.states[:, :-1].reshape(-1, b.states.shape[-1])
            if len(visited):
                v = visited[:, self._axes]
                self._lo = np.minimum(self._lo, v.min(axis=0))
                self._hi = np.maximum(self._hi, v.max(axis=0))
        self.emit("iteration", dict(
            iteration=k, epoch=epoch_after, batch_epoch=e.epoch, J=_json_float(e.J), J_stderr=_json_float(e.J_stderr),
            grad_norm=_json_float(e.grad_norm), step_size=_json_float(e.step_size),
            convergence_statistic=_json_float(e.convergence_statistic), regions=int(e.n_regions_after),
            parameters=int(len(e.params_after)), failed_searches=self._searches_this_iteration if split is None else 0))
        self._searches_this_iteration = 0
        if k % self.view_every == 0 or split is not None or k + 1 == self._iterations:
            self._draw(k, epoch_after, e)
            self._unviewed = None
        else:
            self._unviewed = (k, epoch_after, e)  # drawn at the end if it turns out to be the last

    def _draw(self, k: int, epoch: int, e: IterationDone) -> None:
        """The state view at iteration k: the policy after k's update, the visited range, batch k's trajectories."""
        frame = dict(iteration=k, epoch=epoch, lo=self._lo.copy(), hi=self._hi.copy(),
                     params=np.asarray(e.params_after, np.float64))
        if self.trajectories and k % self.trajectory_every == 0 and e.batch is not None:
            frame.update(self._trajectories(e.batch.states, e.batch.alive))
        self.emit("draw", frame)

    def _trajectories(self, states: np.ndarray, alive: np.ndarray) -> dict:
        """Evenly spaced trajectories, at most trajectory_points states each, on the drawn axes (float32)."""
        n, t1 = states.shape[0], states.shape[1]
        if self._traj_key != (n, t1):  # which trajectories and time steps: fixed for a batch shape
            count = min(self.trajectories, n)
            rows = np.unique(np.linspace(0, n - 1, count).round().astype(np.int64))
            t = np.arange(0, t1, max(1, math.ceil(t1 / self.trajectory_points)))
            if t[-1] != t1 - 1:
                t = np.append(t, t1 - 1)
            self._traj_key, self._traj_rows, self._traj_t = (n, t1), rows, t
        rows, t = self._traj_rows, self._traj_t
        if alive[rows].all():  # no episode ended early: one gather for all strips
            sub = states[rows[:, None], t[None, :]][..., self._axes]  # (R, T, axes)
            return dict(traj_points=sub.reshape(-1, len(self._axes)).astype(np.float32),
                        traj_t=np.tile(t, len(rows)).astype(np.int32),
                        traj_lengths=np.full(len(rows), len(t), np.int32))
        parts, ts, lengths = [], [], []
        for i in rows:
            t_end = int(alive[i].sum()) + 1  # states visited, the final one included
            ti = t[t < t_end]
            if ti[-1] != t_end - 1:
                ti = np.append(ti, t_end - 1)
            parts.append(states[i][ti][:, self._axes])
            ts.append(ti)
            lengths.append(len(ti))
        return dict(traj_points=np.concatenate(parts).astype(np.float32), traj_t=np.concatenate(ts).astype(np.int32),
                    traj_lengths=np.array(lengths, np.int32))

    def _searched(self, e: SplitSearched) -> None:
        r, t = e.result, e.result.test
        self._searches_this_iteration += 1
        frame = dict(iteration=e.iteration, epoch=e.epoch, search=self._search, attempt=e.attempt,
                     region_rank=e.region_rank, region=r.region, axis=r.axis, chosen=int(r.chosen),
                     alpha=e.settings.alpha, min_angles=e.settings.min_angles,
                     thresholds=np.asarray(r.thresholds, np.float64), norm_left=np.asarray(r.norm_left, np.float64),
                     norm_right=np.asarray(r.norm_right, np.float64), chosen_angles=np.asarray(r.chosen_angles, np.float64),
                     **{f: np.asarray(getattr(t, f)) for f in ("n_angles", "rayleigh_p", "mean_angle", "ci_low",
                                                                 "ci_high", "valid")})
        self._search += 1
        self.emit("search", frame)


def _j_star(c) -> float | None:
    """J of the best linear policy, exactly (LQR only): the reference line of the return plot."""
    if not c.env.startswith("lqr"):
        return None
    try:
        return float(best_linear_policy(make_env(c.env), c.sigma, c.horizon, c.gamma)[1])
    except (ValueError, np.linalg.LinAlgError):
        return None


def _partition_fields(p: Partition, boxes) -> dict:
    low, high = boxes
    return dict(n_regions=p.n_regions, tree_axis=p.axis, tree_threshold=p.threshold, tree_left=p.left,
                tree_right=p.right, tree_region=p.region, low=low, high=high)


def _json_float(x: float):
    """JSON has no NaN or infinity: those travel as strings."""
    x = float(x)
    return x if math.isfinite(x) else repr(x)


def _plain(d: dict) -> dict:
    return {k: (v if isinstance(v, (str, int, float, bool)) or v is None else str(v)) for k, v in d.items()}


# -- the recorder -------------------------------------------------------------------------------

class RerunRecorder:
    """A `gaps.events.Recorder` writing the Rerun view of a run to `path` (.rrd).

    trajectories: how many trajectories of each batch are drawn (evenly spaced indices; 0: none);
    trajectory_every: draw them every this many drawn iterations; trajectory_points: at most this
    many points per trajectory (an even stride over time); view_every: the state view is drawn
    every this many iterations, at every split and at the last iteration; projection: the two
    state axes of the partition view when the state has more than two dimensions; color_by: what
    fills a region of a 2-D partition: "norm" (|action mean|) or an action component index;
    metadata: the run's metadata records as in the MCAP file (`gaps.run`, `gaps.versions`;
    default: this process's, see `live_metadata`, with `command_line`); flush_iterations /
    flush_seconds: buffered rows are sent at least this often (flush_seconds=None, the default:
    never by time, so that the chunking, too, depends only on the events and two runs of one
    command give views `rerun rrd compare --unordered` accepts); background: write the .rrd in a
    child process (True for `gaps train`), or in this process (the default). The .rrd is written
    whole when the run ends (`recorders.rerun_rrd.RrdWriter.close`): complete, or absent.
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
        color_by: str | int = "norm",
        metadata: dict[str, dict[str, str]] | None = None,
        command_line: list[str] | None = None,
        flush_seconds: float | None = None,
        flush_iterations: int = 1000,
        recording_id: str | None = None,
        background: bool = False,
        live: str | None = None,
        record_identity=None,
    ) -> None:
        if trajectories < 0 or trajectory_every < 1 or trajectory_points < 2 or view_every < 1:
            raise ValueError("trajectories must be >= 0, trajectory_every >= 1, trajectory_points >= 2, view_every >= 1")
        if len(projection) != 2 or projection[0] == projection[1] or min(projection) < 0:
            raise ValueError(f"projection must be two different state axes; got {projection}")
        if color_by != "norm" and not (isinstance(color_by, int) and color_by >= 0):
            raise ValueError(f"color_by must be 'norm' or an action component index; got {color_by!r}")
        self.path = Path(path) if path is not None else None
        if self.path is not None and self.path.exists() and not force:
            raise RecordingExists(f"{self.path} exists; refusing to overwrite it (use --force)")
        if self.path is not None and not self.path.parent.is_dir():
            raise FileNotFoundError(f"directory {self.path.parent} does not exist")
        options = dict(path=None if self.path is None else str(self.path), flush_seconds=flush_seconds,
                       flush_iterations=flush_iterations, recording_id=recording_id, color_by=color_by, force=force,
                       live=live)
        self._identity = record_identity
        self._target = str(self.path) if self.path is not None else "the live view"
        self._closed = False
        self._child = None
        self._writer = None
        self.error = ""  # why the background writer failed ("" while it works); the .rrd is then incomplete
        meta = metadata if metadata is not None else live_metadata(command_line)
        if background:
            self._child = _start_writer()
            write_frame(self._child.stdin, "open", {**options, "metadata": meta})
            emit = self._send
        else:
            self._writer = RrdWriter(**options, metadata=meta)
            emit = self._writer.frame
        self._frames = ViewFrames(emit, trajectories=trajectories, trajectory_every=trajectory_every,
                                  trajectory_points=trajectory_points, view_every=view_every, projection=projection)
        self.iterations_written = 0

    def _send(self, kind: str, fields: dict) -> None:
        if self.error:
            return
        try:
            write_frame(self._child.stdin, kind, fields)
        except (BrokenPipeError, OSError):  # the view is not the record: training goes on, the error is kept
            self.error = f"the Rerun writer for {self._target} exited early: {self._child_error()}"

    def record(self, event: Event) -> None:
        if self._closed:
            return
        self._frames.record(event)
        if isinstance(event, RunStarted) and self._identity is not None:
            # which record this view shows: known once the record's recorder has the run's start
            identity = self._identity() if callable(self._identity) else self._identity
            self._frames.emit("record", {"identity": str(identity)})
        if isinstance(event, IterationDone):
            self.iterations_written += 1
            if self._child is not None and not self.error:
                try:  # the iteration reaches the writer now: if training dies, the view lacks at most it
                    self._child.stdin.flush()
                except OSError:
                    self.error = f"the Rerun writer for {self._target} exited early: {self._child_error()}"
        elif isinstance(event, RunFinished):  # the run is over: the .rrd is complete (footer) when train() returns
            self.close()

    def close(self) -> None:
        """Send what is buffered and write the footer; with a child, wait for it. Called at RunFinished too.
        A failed background writer does not raise (the MCAP record is what matters): see `error`."""
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            self._writer.close()
        if self._child is not None:
            try:
                self._child.stdin.close()
            except OSError:
                pass
            code = self._child.wait()
            if code != 0 and not self.error:
                self.error = f"the Rerun writer for {self._target} failed (exit {code}): {self._child_error()}"

    def discard(self) -> None:
        """Close without writing anything: no .rrd appears (an existing one stays as it was)."""
        if self._writer is not None and not self._closed:
            self._closed = True
            self._writer.discard()
        self.close()  # a child that never got the run's start writes nothing either

    def _child_error(self) -> str:
        self._child.wait()
        lines = self._child.stderr_text().strip().splitlines()
        return lines[-1] if lines else "no message"


class _Child:
    """The writer process: its stdin carries frames; its stderr is collected by a thread (never blocks it)."""

    def __init__(self, process) -> None:
        self.process, self.stdin = process, process.stdin
        self._err: list[bytes] = []
        self._reader = threading.Thread(target=lambda: self._err.append(process.stderr.read()), daemon=True)
        self._reader.start()

    def wait(self) -> int:
        code = self.process.wait()
        self._reader.join(timeout=5)
        return code

    def stderr_text(self) -> str:
        return b"".join(self._err).decode(errors="replace")


def _start_writer() -> _Child:
    """The writer process: a fork of this one where that is safe, else a new interpreter.

    Safe: on Linux, and while this process has not loaded the SDK's native core itself (an in-process
    writer, `gaps replay to-rerun`): that core keeps threads and runtimes that a fork does not copy."""
    if sys.platform.startswith("linux") and hasattr(os, "fork") and "rerun_bindings" not in sys.modules:
        return _fork_writer()
    return _spawn_writer()


def _fork_writer() -> _Child:
    """A copy of this process (numpy, the frames code: already loaded, no new interpreter to start)
    that keeps only the pipes: every other inherited descriptor is closed at once, so no file,
    lock (the record's) or socket of the trainer lives on in it. It ends with `os._exit`."""
    frames_r, frames_w = os.pipe()
    err_r, err_w = os.pipe()
    try:
        import fcntl  # noqa: PLC0415 - POSIX only

        fcntl.fcntl(frames_w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)  # see _spawn_writer
    except (ImportError, OSError):
        pass
    pid = os.fork()
    if pid == 0:  # the writer
        gc.freeze()  # the trainer's objects are never collected here: a collection would touch (copy) their pages
        code = 1
        try:
            os.dup2(frames_r, 0)
            os.dup2(err_w, 2)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
            os.closerange(3, _max_fd())
            os.setsid()  # a signal to the trainer's group is the trainer's (see _spawn_writer)
            sys.stdout = open(1, "w", closefd=False)  # not the trainer's buffers (never flushed here)
            sys.stderr = open(2, "w", buffering=1, closefd=False)
            os.environ.setdefault("CI", "1")  # no usage analytics from a writer process
            code = serve(0)
        except BaseException as e:  # noqa: BLE001 - reported on the error pipe, the trainer reads it
            try:
                os.write(2, f"rerun writer: {type(e).__name__}: {e}\n".encode(errors="replace"))
            except OSError:
                pass
        finally:
            os._exit(code)
    os.close(frames_r)
    os.close(err_w)
    return _Child(_Forked(pid, os.fdopen(frames_w, "wb", buffering=1 << 16), os.fdopen(err_r, "rb")))


def _max_fd() -> int:
    try:
        return os.sysconf("SC_OPEN_MAX")
    except (ValueError, OSError):
        return 4096


class _Forked:
    """The part of subprocess.Popen that _Child uses, for a forked child."""

    def __init__(self, pid: int, stdin, stderr) -> None:
        self.pid, self.stdin, self.stderr = pid, stdin, stderr
        self.returncode = None

    def wait(self) -> int:
        if self.returncode is None:
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode


def _spawn_writer() -> _Child:
    root = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # the writer's arrays are small
    # Its own session: a signal to the trainer's process group (Ctrl-C, a scheduler's SIGTERM) is the
    # trainer's to handle, even while the writer is still importing; the writer ends with its input.
    process = subprocess.Popen([sys.executable, "-m", "recorders.rerun_rrd"], stdin=subprocess.PIPE,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, bufsize=1 << 16,
                               start_new_session=True)
    try:  # a 1 MiB pipe (Linux): the trainer writes on while the writer is busy for a moment
        import fcntl  # noqa: PLC0415 - POSIX only

        fcntl.fcntl(process.stdin.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
    except (ImportError, OSError):
        pass
    return _Child(process)
