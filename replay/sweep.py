"""Many runs at once: environments x algorithms x seeds, on local processes or a Ray cluster.

A run is the unit of work and its record the unit of result: `DIR/<env>-<algo>-seed<k>.mcap`
holds everything the report needs (`replay.report` reads only the records), and a worker
returns only a status. `DIR/sweep.json` says what the sweep is: its command line, every run's
resolved config, status (`pending`, `running`, `done`, `failed` with the error line,
`interrupted`) and wall time.

Running a sweep again is safe: a complete record with the same resolved config is skipped, an
incomplete one (a crash, Ctrl-C, a preempted or killed worker) is continued exactly
(`replay.resume`), a record whose config differs is an error naming the file, and a file that
cannot be continued (damaged, another program's, a diverged run) fails its run and is left as it
is (`force` re-runs both). Every run goes through `run_one`, whichever the executor, so a sweep on a Ray
cluster writes the same records as one on local processes.
"""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import shutil
import signal
import socket
import stat
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import resource_tracker
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from gaps.config import Config, ConfigError
from gaps.cpu_dispatch import PINNED_ENVIRONMENT
from gaps.envs import MUJOCO_ENVS
from gaps.events import IterationDone, ListRecorder, Tee
from gaps.train import train
from recorders import codec
from recorders.mcap_reader import RecordingError, read_recording
from recorders.mcap_recorder import RECORD_DTYPES, McapRecorder
from recorders.schema import log_time
from recorders.rerun_recorder import RerunRecorder, rerun_path_for
from recorders.rerun_view import to_rerun

from .reaper import Reaper, children
from .resume import NothingToResume, NotStarted, ResumeError, prepare_resume
from .run import open_run

EXECUTORS = ("local", "ray")
MAX_SEEDS = 10_000
MAX_WORKERS = 4096  # runs at once; more than any machine has cores (and Python's pools can hold)
MAX_SWEEP_FILE = 256 << 20  # bytes: far above a sweep.json of MAX_SEEDS seeds x a dozen (env, algo) pairs
RESERVE = ".sweep-reserve"  # room kept for the last sweep.json when the disk fills up
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO}
PARENT_GRACE_S = 3.0  # a worker whose sweep died (kill -9) stops after its iteration, or is ended this long after
# Settings that cannot change what a run records (the engine is bit-identical at any thread count).
NOT_RESULT_SETTINGS = ("threads",)
SWEEP_FILE = "sweep.json"
WORKER_DIED = ("a worker process died (killed, e.g. out of memory) and the runs in progress were stopped; "
               "run the sweep again to continue their records")


class SweepError(ValueError):
    """A sweep that cannot start; the message is one line for the user."""


class SweepWriteError(SweepError):
    """The sweep stopped because its folder could not be written (a full disk, an I/O error):
    sweep.json says where every run stands, the records read up to their last complete iteration."""


def parse_list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",")]
    if not text.strip() or any(not x for x in items):
        raise SweepError(f"--{what}: a comma-separated list, e.g. lqr1d,minigolf; got {text!r}")
    return list(dict.fromkeys(items))


def parse_out(text: str) -> Path:
    if not text.strip():  # (e.g. an unset shell variable: not the current folder)
        raise SweepError(f"--out {text!r}: give the directory of the records, e.g. --out runs/lqr1d")
    return Path(text)


def parse_seeds(text: str) -> list[int]:
    """'5' -> 0..4, '3-7' -> 3..7, '0,4,9' -> those."""
    t = text.strip()
    try:
        if "," in t:
            seeds = [int(x) for x in t.split(",")]
        elif "-" in t.lstrip("-"):
            low, high = (int(x) for x in t.split("-", 1))
            if high < low:
                raise ValueError
            seeds = range(low, high + 1)
        else:
            seeds = range(int(t))
    except ValueError:
        raise SweepError(f"--seeds: a count (5: seeds 0-4), a range (3-7) or a list (0,4,9); got {text!r}") from None
    # (a range is counted before it becomes a list: --seeds 10^12 must not fill the memory)
    if (seeds.stop - seeds.start if isinstance(seeds, range) else len(seeds)) > MAX_SEEDS:
        raise SweepError(f"--seeds {text}: at most {MAX_SEEDS} seeds")
    if not seeds:
        raise SweepError(f"--seeds {text}: no seeds; the number of seeds must be >= 1 (or a range 3-7, or a list 0,4,9)")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds {text}: seeds must be distinct and >= 0")
    return list(seeds)


@dataclass(frozen=True)
class RecordOptions:
    """How every run of the sweep is recorded (the recording flags of `gaps train`)."""

    record_batches: str = "all"
    record_dtype: str = "float64"
    compression: str = "zstd"
    rerun: bool = True
    live: str | None = None  # a viewer's gRPC URL every run streams to (`gaps sweep --live-web`; not a record setting)


@dataclass(frozen=True)
class RunSpec:
    config: Config  # resolved
    path: Path

    @property
    def name(self) -> str:
        return self.path.stem

    def as_dict(self) -> dict:
        c = self.config
        return {"name": self.name, "env": c.env, "algo": c.algo, "seed": c.seed, "path": str(self.path),
                "config": c.to_dict()}


def plan(envs: list[str], algos: list[str], seeds: list[int], settings: dict, out: Path) -> list[RunSpec]:
    """One resolved config per (env, algo, seed); `settings`: the other Config fields given
    (None: the preset's). MuJoCo runs default to one simulation thread, so K workers use K cores."""
    specs = []
    for env in envs:
        for algo in algos:
            for seed in seeds:
                values = {k: v for k, v in settings.items() if k not in ("env", "algo", "seed")}
                if env in MUJOCO_ENVS and not values.get("threads"):
                    values["threads"] = 1
                try:
                    config = Config(**{**values, "env": env, "algo": algo, "seed": seed}).resolved()
                except ConfigError as e:
                    raise SweepError(f"{env}, {algo}: {e}") from None
                specs.append(RunSpec(config, out / f"{env}-{algo}-seed{seed}.mcap"))
    return specs


def result_settings(config: Config) -> dict:
    d = config.to_dict()
    for name in NOT_RESULT_SETTINGS:
        d.pop(name, None)
    return d


# -- what is on disk already ------------------------------------------------------------------

@dataclass
class Existing:
    state: str  # "missing", "done", "incomplete", "differs" or "link" (a symbolic link to nothing)
    detail: str = ""
    iterations: int = 0  # complete iterations recorded
    summary: dict = field(default_factory=dict)  # for "done": the run's status line


def existing(spec: RunSpec) -> Existing:
    if spec.path.is_symlink() and not spec.path.exists():
        return Existing("link", f"a symbolic link to a missing file ({os.readlink(spec.path)})")
    if not spec.path.exists():
        return Existing("missing")
    try:
        with open_run(spec.path) as run:
            recorded, asked = result_settings(run.config), result_settings(spec.config)
            differences = sorted(k for k in set(recorded) | set(asked) if recorded.get(k) != asked.get(k))
            if differences:
                shown = "; ".join(f"{k}: {recorded.get(k)!r} recorded, {asked.get(k)!r} asked" for k in differences[:3])
                return Existing("differs", shown, run.n_iterations)
            if run.complete and run.finished is not None and run.finished.reason == "iterations" \
                    and run.n_iterations == run.config.iterations:
                return Existing("done", iterations=run.n_iterations, summary=run_summary(run))
            why = run.problem or (f"ended: {run.finished.reason}" if run.finished else "no end")
            return Existing("incomplete", why, run.n_iterations)
    except RecordingError as e:
        return Existing("incomplete", str(e))


def run_summary(run) -> dict:
    """What a sweep and its report say of one record."""
    ev = run.evaluation
    return {
        "iterations": run.n_iterations,
        "final_J": ev.J if ev is not None else None,
        "eval_episodes": ev.episodes if ev is not None else None,
        "params": int(run.params_at(run.n_iterations).size) if run.n_iterations else int(run.started.initial_params.size),
        "splits": len(run.splits),
        "wall_time_s": run.wall_time(),
    }


def result_summary(result, wall_s: float) -> dict:
    """`run_summary` of a run trained whole in this process, from its result (reading the record
    back cost about a tenth of a short run)."""
    ev = result.evaluation
    return {
        "iterations": int(len(result.J)),
        "final_J": ev.J if ev is not None else None,
        "eval_episodes": ev.episodes if ev is not None else None,
        "params": int(result.policy.params.size),
        "splits": int(result.n_splits),
        "wall_time_s": wall_s,
    }


# -- one run, in a worker ---------------------------------------------------------------------

def running_marker(path: Path) -> Path:
    """RECORD.mcap.running: the host and pid of the process running it, while it runs."""
    return path.with_name(path.name + ".running")


class StopWhenSet:
    """Raises KeyboardInterrupt after an iteration once `event` is set, or once the process that
    started this worker is gone: the run ends cleanly (RunFinished 'interrupted', a complete
    record) and can be continued later."""

    def __init__(self, event, parent: int | None = None) -> None:
        self.event, self.parent = event, parent

    def record(self, e) -> None:
        if not isinstance(e, IterationDone):
            return
        if (self.event is not None and self.event.is_set()) or (self.parent is not None and os.getppid() != self.parent):
            raise KeyboardInterrupt

    def close(self) -> None:
        pass


def run_one(spec: dict, options: dict, command_line: list[str], force: bool = False, stop=None,
            parent: int | None = None) -> dict:
    """Train (or continue) one run of a sweep into its record; returns its status line.

    Runs in a worker (a local process or a Ray task). A partial record left by an earlier
    attempt (a crash, a killed worker) is continued exactly; a complete one is left alone;
    `force` starts afresh. The run's host and pid are in `RECORD.running` while it runs."""
    t0 = time.monotonic()
    config = Config.from_dict(spec["config"])
    path = Path(spec["path"])
    opts = RecordOptions(**options)
    marker = running_marker(path)
    marker.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started_unix": time.time()}))
    outcome = {"status": "failed", "error": "", "resumed": False}
    fresh = None
    try:
        found = existing(RunSpec(config, path))
        state = "missing" if force else found.state
        if state == "differs":
            raise SweepError(f"{path} holds a run with other settings")
        if state == "link":
            raise SweepError(f"{path} is {found.detail}; refusing to replace it (--force replaces the link)")
        if state == "incomplete":
            try:
                res = prepare_resume(path, command_line=command_line)
                res.publish()
                outcome["resumed"] = True
                live = _live_view_of_prefix(path, opts.live, command_line) if opts.live else None
                try:
                    train(res.config, Tee(res.recorder, *([live] if live else []), StopWhenSet(stop, parent)),
                          start=res.state)
                finally:
                    res.recorder.close()
                    res.release()
                    if live is not None:
                        live.close()
                if opts.rerun:
                    to_rerun(path, force=True)
            except NothingToResume:
                pass
            except NotStarted:  # cut before the run began: nothing to lose, start afresh
                state = "missing"
            except ResumeError as e:  # damaged, foreign, diverged ...: never replaced unless forced
                raise SweepError(f"{e}; the file is left as it is (--force re-runs it)") from None
        if state == "missing":
            record = McapRecorder(path, force=True, record_dtype=opts.record_dtype, compression=opts.compression,
                                  record_batches=opts.record_batches, command_line=command_line)
            sinks = [record]
            try:
                if opts.rerun or opts.live:
                    sinks.append(RerunRecorder(rerun_path_for(path) if opts.rerun else None, force=True,
                                               command_line=command_line, record_identity=lambda: record.identity,
                                               live=opts.live))
                t_train = time.monotonic()
                fresh = train(config, Tee(*sinks, StopWhenSet(stop, parent)))
                t_train = time.monotonic() - t_train
            finally:
                for sink in sinks:
                    sink.close()
        if fresh is not None:  # a whole run in this process: its result says what its record holds
            outcome.update(result_summary(fresh, t_train))
            finished = fresh.reason
        else:  # continued (or left alone): the record says
            with open_run(path) as run:
                outcome.update(run_summary(run))
                finished = run.finished.reason if run.finished else "cut short"
        outcome["status"] = {"iterations": "done", "interrupted": "interrupted"}.get(finished, "failed")
        if outcome["status"] == "failed":
            outcome["error"] = f"the run ended: {finished}"
    except KeyboardInterrupt:
        outcome["status"] = "interrupted"
        _recorded(path, outcome)  # (it ended as an interrupted run)
    except Exception as e:  # a failed run is reported; the sweep goes on with the others
        first = str(e).splitlines()[0] if str(e) else ""
        outcome["error"] = f"{type(e).__name__}: {first}"[:500]
        outcome["write_error"] = isinstance(e, OSError) and e.errno in WRITE_ERRNOS  # (the sweep stops: a full disk)
        outcome["traceback"] = traceback.format_exc(limit=8)[-4000:]
        if not isinstance(e, SweepError):  # (a record that ended early, e.g. diverged; not one left alone)
            _recorded(path, outcome)
    finally:
        marker.unlink(missing_ok=True)
    outcome["worker_wall_s"] = time.monotonic() - t0
    return outcome


def _live_view_of_prefix(path: Path, live: str, command_line: list[str]) -> RerunRecorder:
    """A live view of a run being continued: the iterations its record holds are streamed first."""
    recording = read_recording(path)
    view = RerunRecorder(None, metadata=recording.metadata, live=live, command_line=command_line)
    for event in recording.events:
        view.record(event)
    return view


def _recorded(path: Path, outcome: dict) -> None:
    """Add what the record holds now to `outcome`, if it can be read."""
    try:
        with open_run(path) as run:
            outcome.update(run_summary(run))
    except (RecordingError, OSError, ValueError, IndexError):  # (as gaps report: a record it cannot read)
        pass


# -- executors ----------------------------------------------------------------------------------

_WORKER_STOP = None  # the sweep's stop event, in a local worker process


def _init_local_worker(stop, parent: int) -> None:
    global _WORKER_STOP
    _WORKER_STOP = stop
    # A signal to the sweep's process group (Ctrl-C, kill -TERM -PGID, a closed terminal's SIGHUP)
    # must reach only the sweep, which asks the runs to stop after their current iteration through
    # the event: the worker leaves the group (and ignores Ctrl-C until it has).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.setsid()
    watch_parent(parent)


def watch_parent(parent: int, grace: float = PARENT_GRACE_S) -> threading.Thread:
    """End this worker soon after the sweep process `parent` is gone (kill -9 leaves its workers
    orphaned, in their own session): `StopWhenSet` stops the run cleanly after its iteration, and
    a thread here ends the process `grace` seconds later if it still runs -- inside a long
    iteration or evaluation (the record then reads up to its last complete iteration, as after
    any kill, and the next sweep continues it). On Linux the kernel tells at once
    (PR_SET_PDEATHSIG, a signal that only wakes the thread); elsewhere the thread looks every
    0.2 s."""
    gone = threading.Event()
    if sys.platform.startswith("linux"):
        try:
            import ctypes  # noqa: PLC0415

            signal.signal(signal.SIGUSR1, lambda *_: gone.set())
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0)
        except (OSError, AttributeError, ValueError):
            pass  # the thread's own look is enough

    def watch() -> None:
        while os.getppid() == parent:  # (the signal also comes when the thread that started us ends)
            gone.wait(0.2)
            gone.clear()
        time.sleep(grace)
        os.kill(os.getpid(), signal.SIGKILL)

    thread = threading.Thread(target=watch, name="gaps-parent-watch", daemon=True)
    thread.start()
    return thread


def _run_local(spec: dict, options: dict, command_line: list[str], force: bool, parent: int) -> dict:
    outcome = run_one(spec, options, command_line, force, _WORKER_STOP, parent)
    if os.getppid() != parent:  # the sweep is gone (kill -9): nobody reads the outcome or sends more work
        os._exit(0)
    return outcome


def _start_resource_tracker() -> None:
    """multiprocessing's helper process, started now with SIGHUP ignored (it ignores SIGINT and
    SIGTERM itself; an ignored disposition survives exec): a closed terminal's SIGHUP to the
    sweep's group must not kill it, or the sweep ends with its traceback."""
    if threading.current_thread() is not threading.main_thread():
        resource_tracker.ensure_running()
        return
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        resource_tracker.ensure_running()
    finally:
        signal.signal(signal.SIGHUP, previous)


class LocalExecutor:
    """A pool of worker processes on this machine; nothing to install or start."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.context = multiprocessing.get_context("spawn")
        _start_resource_tracker()
        self.stop = self.context.Event()
        self.workers = workers
        self.pool = self._new_pool()
        self._markers: dict = {}  # future -> the run's marker, removed here if its worker dies

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=self.context, initializer=_init_local_worker,
                                   initargs=(self.stop, os.getpid()))

    def submit(self, spec: dict, options: dict, command_line: list[str], force: bool):
        try:
            future = self.pool.submit(_run_local, spec, options, command_line, force, os.getpid())
        except BrokenProcessPool:  # a worker died: the remaining runs go to a new pool
            self.pool.shutdown(wait=False)
            self.pool = self._new_pool()
            future = self.pool.submit(_run_local, spec, options, command_line, force, os.getpid())
        self._markers[future] = running_marker(Path(spec["path"]))
        return future

    def wait_any(self, handles, timeout: float):
        done, _ = wait(handles, timeout=timeout, return_when=FIRST_COMPLETED)
        out = []
        for h in done:
            marker = self._markers.pop(h, None)
            try:
                out.append((h, h.result()))
            except BrokenProcessPool:  # its record reads up to its last complete iteration and can be continued
                if marker is not None:
                    marker.unlink(missing_ok=True)
                out.append((h, {"status": "failed", "error": WORKER_DIED}))
        return out

    def request_stop(self, handles) -> None:
        self.stop.set()

    def shutdown(self, now: bool = False) -> None:
        if now:
            for process in list(getattr(self.pool, "_processes", {}).values()):
                process.kill()  # records stay readable up to their last complete iteration
        self.pool.shutdown(wait=not now, cancel_futures=True)


class RayExecutor:
    """Each run a Ray task: a local Ray instance, or an existing cluster (`address`). On a
    cluster the sweep's directory must be storage every node sees; it is checked first."""

    name = "ray"

    def __init__(self, workers: int, address: str | None, out: Path) -> None:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # bind 127.0.0.1 when local
        import ray  # noqa: PLC0415 - only the ray executor needs it (and it takes a while)

        self.ray = ray
        self.started_here = not ray.is_initialized()
        if address not in (None, "auto") and self.started_here:
            _check_reachable(address)
        self._reaper = Reaper(None)
        try:
            if address is None:
                before = children(os.getpid()) if self.started_here else set()
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
                # What ray.init started here (its node processes) ends with this process, and so
                # does all they start: ended by the reaper, also after a kill -9 of the sweep.
                self._reaper = Reaper.start(children(os.getpid()) - before)
            elif self.started_here:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
        except Exception as e:  # ConnectionError, ValueError, RuntimeError, ...
            raise SweepError(f"cannot reach a Ray cluster at {address!r}: {str(e).splitlines()[0][:200]}") from None
        # The workers compute with the pinned CPU paths too (gaps.cpu_dispatch): a Ray worker may import
        # numpy before it imports gaps, and on a cluster it does not inherit this process's environment.
        pinned = {name: os.environ[name] for name in PINNED_ENVIRONMENT if name in os.environ}
        self.task = ray.remote(num_cpus=1, max_retries=3,
                               runtime_env={"env_vars": pinned} if pinned else None)(run_one)
        self.workers = workers
        try:
            self._check_storage(out)
        except BaseException:
            self.shutdown()
            raise

    def _check_storage(self, out: Path) -> None:
        """Every node must be able to write the sweep's directory."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy  # noqa: PLC0415

        ray = self.ray
        probe = ray.remote(num_cpus=0)(_probe_directory)
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        checks = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                  .remote(str(out), n["NodeID"]) for n in nodes]
        for node, problem in zip(nodes, ray.get(checks, timeout=120)):
            if problem:
                raise SweepError(f"Ray node {node.get('NodeManagerAddress')} cannot write {out} ({problem}); on a "
                                 "cluster the sweep's directory must be storage every node sees")

    def submit(self, spec: dict, options: dict, command_line: list[str], force: bool):
        return self.task.remote(spec, options, command_line, force)

    def wait_any(self, handles, timeout: float):
        ready, _ = self.ray.wait(list(handles), num_returns=1, timeout=timeout)
        out = []
        for h in ready:
            try:
                out.append((h, self.ray.get(h)))
            except Exception as e:  # the task failed past its retries, or was cancelled
                cancelled = isinstance(e, self.ray.exceptions.TaskCancelledError)
                out.append((h, {"status": "interrupted" if cancelled else "failed",
                                "error": "" if cancelled else f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}))
        return out

    def request_stop(self, handles) -> None:
        for h in handles:
            self.ray.cancel(h)  # KeyboardInterrupt in the task: the run records its end

    def shutdown(self, now: bool = False) -> None:
        if self.started_here:
            self.ray.shutdown()
        self._reaper.stop()  # (what Ray leaves behind: its agents outlive ray.shutdown by seconds)


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # and an empty SETTINGS frame


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Ray waits minutes for an address that does not answer; ask it first, briefly: a Ray head
    (its GCS, or a Ray Client server for ray://) is a gRPC server, which answers the HTTP/2
    connection preface with its SETTINGS frame at once. Refused unless it does within `timeout`."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SweepError(f"--ray-address must be HOST:PORT (e.g. 127.0.0.1:6379) or auto; got {address!r}")
    deadline = time.monotonic() + timeout
    hint = "give HOST:PORT of its head node (ray start --head prints it) or auto"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as conn:
            conn.sendall(HTTP2_PREFACE)
            reply = b""
            while len(reply) < 9:
                conn.settimeout(max(deadline - time.monotonic(), 0.01))
                part = conn.recv(9 - len(reply))
                if not part:
                    break
                reply += part
    except socket.timeout:
        raise SweepError(f"cannot reach a Ray cluster at {address!r}: it does not answer (nothing within "
                         f"{timeout:g} s); {hint}") from None
    except (OSError, ValueError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e) or type(e).__name__
        raise SweepError(f"cannot reach a Ray cluster at {address!r} ({why}); {hint}") from None
    if len(reply) < 9 or reply[3] != 4:  # (frame type 4: SETTINGS)
        raise SweepError(f"cannot reach a Ray cluster at {address!r}: what answers there is not a Ray head "
                         f"(no gRPC server); {hint}")


def _probe_directory(out: str, node: str) -> str:
    """'' if this node can create, read and remove a file in `out`, else what failed."""
    probe = Path(out) / f".write-check-{node[:12]}-{os.getpid()}"
    try:
        probe.write_text(node)
        ok = probe.read_text() == node
        probe.unlink()
        return "" if ok else "read back something else"
    except OSError as e:
        return f"{e.strerror or e}"


# -- the sweep ----------------------------------------------------------------------------------

@dataclass
class RunStatus:
    spec: RunSpec
    status: str = "pending"
    error: str = ""
    summary: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {**self.spec.as_dict(), "status": self.status, "error": self.error, **self.summary}


class SweepFile:
    """DIR/sweep.json, rewritten atomically at every change. Runs of earlier sweeps into the same
    DIR that this one does not include are kept (with their last known status), and the earlier
    command lines are listed in `earlier_command_lines`.

    The earlier file is read only if it is a regular file of a sane size (never through a link,
    a FIFO or a device); one that cannot be read whole (not JSON, too deep, wrong types) is
    moved aside to sweep.json.broken-<time>, what it holds of use is carried over, and `note`
    says so. `reserve()` keeps room for the last write: when the disk fills up, `write(final=True)`
    first frees it, so that sweep.json still ends up saying where every run stands."""

    def __init__(self, out: Path, command_line: list[str], executor: str, workers: int, options: RecordOptions) -> None:
        self.path = out / SWEEP_FILE
        self.head = {"command_line": " ".join(command_line), "created_unix": time.time(), "executor": executor,
                     "workers": workers, "record_options": {k: v for k, v in asdict(options).items() if k != "live"}}
        self.earlier: list[dict] = []
        self.note = ""
        self._size = 0
        previous, why = _read_sweep_file(self.path)
        if previous is not None:
            runs = previous.get("runs", [])
            runs = runs if isinstance(runs, list) else []
            self.earlier = [r for r in runs if isinstance(r, dict) and isinstance(r.get("name"), str)]
            history = previous.get("earlier_command_lines", [])
            history = (history if isinstance(history, list) else []) + [previous.get("command_line", "")]
            self.head["earlier_command_lines"] = [c for c in history if isinstance(c, str) and c]
            if len(self.earlier) < len(runs) or len(self.head["earlier_command_lines"]) < len(history) or \
                    not isinstance(previous.get("runs", []), list):
                why = "parts of it are not what a sweep.json holds"
        if why:
            aside = _move_aside(self.path)
            kept = "; its command lines and runs are carried over" if previous is not None else ""
            self.note = f"{self.path} could not be read whole ({why}): moved to {aside.name}{kept}"

    def reserve(self) -> None:
        """Keep room (a hidden file beside sweep.json) for the last write; OSError if there is none."""
        size = max(1 << 20, 4 * self._size)
        fd = os.open(self.path.with_name(RESERVE), os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o600)
        try:
            try:
                os.posix_fallocate(fd, 0, size)
            except (AttributeError, OSError) as e:  # (a file system without fallocate: write the bytes)
                if isinstance(e, OSError) and e.errno in WRITE_ERRNOS:
                    raise
                os.ftruncate(fd, 0)
                for _ in range(size >> 16):
                    os.write(fd, bytes(1 << 16))
        finally:
            os.close(fd)

    def release(self) -> None:
        self.path.with_name(RESERVE).unlink(missing_ok=True)

    def write(self, runs: list[RunStatus], final: bool = False) -> None:
        mine = [r.as_dict() for r in runs]
        names = {r["name"] for r in mine}
        every = [r for r in self.earlier if r["name"] not in names] + mine
        doc = {**self.head, "updated_unix": time.time(), "runs": every,
               "counts": {s: sum(r.get("status") == s for r in every)
                          for s in ("done", "running", "pending", "failed", "interrupted")}}
        text = json.dumps(doc, indent=1, allow_nan=False, default=_json_default)
        if final:
            self.release()
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".sweep-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self._size = len(text)


def _read_sweep_file(path: Path) -> tuple[dict | None, str]:
    """(the earlier sweep.json, '') if it can be read; (None, why not) if it cannot; (None, '')
    if there is none. SweepError for what must not be read or replaced at all."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None, ""
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise SweepError(f"{path} is a symbolic link; refusing to read it or replace it (remove the link, "
                             "or use another --out)") from None
        raise SweepError(f"cannot read {path}: {e.strerror or e}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        if stat.S_ISDIR(st.st_mode):
            raise SweepError(f"cannot write {path}: it is a directory")
        raise SweepError(f"{path} is not a regular file (a FIFO or a device); refusing to read it or replace it")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > MAX_SWEEP_FILE:
            return None, f"{st.st_size} bytes, more than a sweep.json holds"
        data = f.read(MAX_SWEEP_FILE + 1)
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError, UnicodeDecodeError) as e:  # (RecursionError: '[' * 10**5)
        return None, f"not JSON: {type(e).__name__}"
    if not isinstance(doc, dict):
        return None, "not a JSON object"
    return doc, ""


def _move_aside(path: Path) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    for n in range(1000):
        aside = path.with_name(f"{path.name}.broken-{stamp}" + (f"-{n}" if n else ""))
        try:
            os.link(path, aside)  # (never over an existing file)
        except FileExistsError:
            continue
        except OSError:  # no hard links here: check, then rename
            if os.path.lexists(aside):
                continue
            os.rename(path, aside)
            return aside
        os.unlink(path)
        return aside
    raise SweepError(f"cannot move {path} aside")  # pragma: no cover


def _json_default(x):
    return None


def _finite(x):
    return x if isinstance(x, (int, float)) and x == x and abs(x) != float("inf") else None


class Progress:
    """One overall bar (runs done / total, ETA) and one line per finished run, on `stream`."""

    def __init__(self, total: int, already: int, workers: int, stream=sys.stderr, quiet: bool = False) -> None:
        self.total, self.done, self.workers, self.stream, self.quiet = total, already, workers, stream, quiet
        self.finished_here = 0
        self.start = time.monotonic()
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self._last_bar = 0.0

    def _print(self, text: str, end: str = "\n") -> None:
        if not self.quiet:
            print(text, file=self.stream, end=end, flush=True)

    def run_finished(self, r: RunStatus) -> None:
        self.done += 1
        self.finished_here += 1
        c, s = r.spec.config, r.summary
        if r.status == "done":
            J = _finite(s.get("final_J"))
            params, splits = s.get("params"), s.get("splits")
            what = (f"evaluated J {J:.5g} ({s.get('eval_episodes')} episodes)" if J is not None else "J not evaluated") + \
                   f", {params} parameter{'s' if params != 1 else ''}, {splits} split{'s' if splits != 1 else ''}, " \
                   f"{s.get('wall_time_s') or 0:.1f} s"
        elif r.status == "interrupted":
            what = (f"stopped after {s['iterations']} iterations" if s.get("iterations") is not None else "stopped") + \
                   "; run the same sweep again to continue it"
        else:
            what = r.error or "(no message)"
        if self.tty:
            self._print("\r\033[K", end="")
        self._print(f"  [{self.done}/{self.total}] {c.env} {c.algo} seed {c.seed}: {r.status}: {what}")
        self.bar(running=None, force=self.tty)

    def bar(self, running: int | None, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_bar < (1.0 if self.tty else 60.0):
            return
        self._last_bar = now
        elapsed = now - self.start
        left = self.total - self.done
        eta = elapsed / self.finished_here * left if self.finished_here else None
        width = 24
        filled = int(width * self.done / max(self.total, 1))
        text = (f"sweep [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs"
                + (f", {running} running" if running else "") + f", {_duration(elapsed)} elapsed"
                + (f", ETA {_duration(eta)}" if eta is not None and left else ""))
        if self.tty:
            self._print("\r\033[K" + text, end="")
        else:
            self._print(text)

    def close(self) -> None:
        if self.tty:
            self._print("")


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else (
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s")


def projected_bytes(specs: list[RunSpec], remaining: dict[str, int], options: RecordOptions, scratch: Path) -> dict:
    """Bytes each run is expected to write, from a two-iteration record of each (env, algo) made
    for real (in `scratch`): the file's fixed part (header, schemas, metadata, the run's start,
    summary) once, plus the second iteration's chunk per iteration still to run. With
    --record-batches searches the batch counts at most once per convergence window (an attempt
    needs a window of its epoch), and never for GPOMDP (it does not search)."""
    per: dict[tuple[str, str], tuple[int, int, int]] = {}  # (fixed, per iteration, of which the batch)
    for spec in specs:
        key = (spec.config.env, spec.config.algo)
        if key in per or remaining.get(spec.name, 0) == 0:
            continue
        probe = scratch / f".estimate-{key[0]}-{key[1]}.mcap"
        events = ListRecorder()
        rec = McapRecorder(probe, force=True, record_dtype=options.record_dtype, compression=options.compression)
        try:  # (the probe is removed whatever happens, e.g. Ctrl-C: a report would read it)
            try:
                train(Config(**{**spec.config.to_dict(), "iterations": 2, "eval_episodes": 0}), Tee(rec, events))
            finally:
                rec.close()
            total = probe.stat().st_size
            with open(probe, "rb") as f:
                chunks = make_reader(f).get_summary().chunk_indexes
        finally:
            probe.unlink(missing_ok=True)
        second = next(c for c in chunks if c.message_start_time == log_time(1))  # (the first holds the schemas)
        iteration = second.chunk_length + second.message_index_length
        message = codec.encode_iteration(events.of(IterationDone)[1], RECORD_DTYPES[options.record_dtype])
        batch = iteration * message["/iteration/batch"].ByteSize() / max(second.uncompressed_size, 1)
        per[key] = (max(total - 2 * iteration, 0), iteration, int(batch))
    out = {}
    for spec in specs:
        n = remaining.get(spec.name, 0)
        if n == 0:
            continue
        fixed, iteration, batch = per[(spec.config.env, spec.config.algo)]
        if options.record_batches == "all":
            size = fixed + iteration * n
        else:
            searches = spec.config.algo == "gaps" and options.record_batches == "searches"
            with_batch = n / spec.config.convergence_window if searches else 0
            size = fixed + (iteration - batch) * n + batch * with_batch
        out[spec.name] = int(size)
    return out


@dataclass
class SweepResult:
    runs: list[RunStatus]
    interrupted: bool
    wall_s: float
    signal: int | None = None  # the first signal that stopped the sweep (SIGINT, SIGTERM, SIGHUP), if one did

    @property
    def failed(self) -> list[RunStatus]:
        return [r for r in self.runs if r.status == "failed"]


def sweep(
    specs: list[RunSpec],
    out: Path,
    *,
    workers: int,
    executor: str = "local",
    ray_address: str | None = None,
    options: RecordOptions = RecordOptions(),
    force: bool = False,
    command_line: list[str] | None = None,
    stream=sys.stderr,
    quiet: bool = False,
) -> SweepResult:
    """Run every spec not already complete in `out`; see the module docstring. One sweep at a time
    writes into `out` (it is locked); a full disk stops the sweep with `SweepWriteError`."""
    command_line = command_line or ["gaps", "sweep"]
    if not 1 <= workers <= MAX_WORKERS:
        raise SweepError(f"--workers must be in 1..{MAX_WORKERS}; got {workers}")
    if executor not in EXECUTORS:
        raise SweepError(f"--executor must be one of {', '.join(EXECUTORS)}; got {executor!r}")
    if executor == "ray" and ray_address not in (None, "auto"):
        _check_reachable(ray_address)  # before anything else: fail fast
    _check_directory(out)
    lock = _lock_folder(out)
    try:
        return _sweep(specs, out, workers, executor, ray_address, options, force, command_line, stream, quiet)
    finally:
        os.close(lock)


def _sweep(specs, out, workers, executor, ray_address, options, force, command_line, stream, quiet) -> SweepResult:
    _remove_leftovers(out)
    runs = [RunStatus(s) for s in specs]
    remaining = {}
    for r in runs:
        found = existing(r.spec)
        if found.state == "differs" and not force:
            raise SweepError(f"{r.spec.path} exists with other settings ({found.detail}); refusing to overwrite it "
                             "(--force re-runs it, or use another --out)")
        if found.state == "link" and not force:
            raise SweepError(f"{r.spec.path} is {found.detail}; refusing to replace it (--force replaces the link, "
                             "or use another --out)")
        if found.state == "done" and not force:
            r.status, r.summary = "done", found.summary
        else:
            left = r.spec.config.iterations - (0 if force or found.state == "differs" else found.iterations)
            remaining[r.spec.name] = max(left, 0)
    todo = [r for r in runs if r.status != "done"]
    if todo:
        sizes = projected_bytes([r.spec for r in todo], remaining, options, out)
        need, free = sum(sizes.values()), shutil.disk_usage(out).free
        _say(stream, quiet, f"gaps sweep: {len(runs)} run{'s' if len(runs) != 1 else ''} ({len(runs) - len(todo)} "
             f"already complete), {executor} executor, {workers} worker{'s' if workers != 1 else ''}; projected "
             f"record size {_size(need)} ({_size(free)} free in {out})")
        if need > 0.95 * free:
            raise SweepError(f"the records would need about {_size(need)} and {out} has {_size(free)} free; "
                             "--record-batches searches keeps the samples only where a split search ran")
    sweep_file = SweepFile(out, command_line, executor, workers, options)
    if sweep_file.note:
        _say(stream, False, f"gaps sweep: note: {sweep_file.note}")
    try:
        sweep_file.write(runs)
        sweep_file.reserve()
    except OSError as e:  # (before any run starts)
        sweep_file.release()
        kind = SweepWriteError if e.errno in WRITE_ERRNOS else SweepError
        raise kind(f"cannot write {sweep_file.path}: {e.strerror or e}") from None
    try:
        return _run_all(runs, todo, out, workers, executor, ray_address, options, force, command_line, sweep_file,
                        stream, quiet)
    finally:
        sweep_file.release()


def _run_all(runs, todo, out, workers, executor, ray_address, options, force, command_line, sweep_file, stream,
             quiet) -> SweepResult:
    progress = Progress(len(runs), len(runs) - len(todo), workers, stream, quiet)
    t0 = time.monotonic()
    interrupted, disk = False, None
    stops = _interrupts_stop()
    if todo:
        with stops:
            pool = LocalExecutor(workers) if executor == "local" else RayExecutor(workers, ray_address, out)
            try:
                interrupted, disk = _dispatch(pool, todo, runs, options, command_line, force, sweep_file, progress)
            finally:
                pool.shutdown(now=interrupted == "now")
    progress.close()
    try:
        sweep_file.write(runs, final=disk is not None)
    except OSError as e:
        if e.errno not in WRITE_ERRNOS:
            raise
        disk = disk or f"cannot write {sweep_file.path}: {e.strerror or e}"
        raise SweepWriteError(f"{disk}; {sweep_file.path} could not be brought up to date either") from None
    if disk is not None:
        pending = sum(r.status == "pending" for r in runs)
        raise SweepWriteError(f"{disk}; the sweep stopped ({pending} runs not started); {sweep_file.path} says "
                              "where every run stands: make room and run the same sweep again to continue")
    return SweepResult(runs, bool(interrupted), time.monotonic() - t0, stops.signum)


def _size(n: float) -> str:
    """Bytes for people: 870 kB, 12.4 MB, 3.2 GB (the sweep's projections range over all of these)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} bytes"


def _lock_folder(out: Path) -> int:
    """An exclusive lock on the sweep's folder itself (flock on the directory: nothing is left
    behind, and the kernel releases it when the sweep dies), held for the whole sweep."""
    fd = os.open(out, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        import fcntl  # noqa: PLC0415 - POSIX; elsewhere the folder is not locked

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except ImportError:  # pragma: no cover
        pass
    except BlockingIOError:
        os.close(fd)
        raise SweepError(f"another gaps sweep is writing into {out} (it holds the folder); refusing to run a second "
                         "one there at once: wait for it, or use another --out") from None
    except OSError:  # (a file system without locks, e.g. some network ones: the sweep runs unlocked)
        pass
    return fd


def _remove_leftovers(out: Path) -> None:
    """Files only a sweep makes in its folder, left by one killed (-9) while it had them: its size
    probes, a half-written sweep.json and the write checks. (No other sweep runs here: we hold
    the folder; a record's own temporaries are removed by its next writer.)"""
    for pattern in (".estimate-*.mcap", ".sweep-*.json", ".write-check-*"):
        for leftover in out.glob(pattern):
            if leftover.is_file() and not leftover.is_symlink():
                leftover.unlink(missing_ok=True)


def _dispatch(pool, todo, runs, options, command_line, force, sweep_file, progress):
    """Run `todo` on `pool`; returns (interrupted: False, True or "now", the full-disk error or None).
    A full disk (a run's record or sweep.json could not be written) stops the sweep as Ctrl-C
    does: no run is started, the running ones stop after their iteration."""
    queue = list(todo)
    running: dict = {}
    stopping = False
    disk: list[str] = []  # the first write error, once the disk is full
    opts = asdict(options)

    def write() -> None:
        if disk:
            return  # (the last write, with the room kept for it, comes when the runs have stopped)
        try:
            sweep_file.write(runs)
        except OSError as e:
            if e.errno not in WRITE_ERRNOS:
                raise
            stop_for(f"cannot write {sweep_file.path}: {e.strerror or e}")

    def stop_for(error: str) -> None:
        nonlocal stopping
        disk.append(error)
        if not stopping:
            stopping = True
            _say(progress.stream, False, f"\ngaps sweep: stopping: {error}; the running runs stop after their "
                 "current iteration, the rest stay pending")
            pool.request_stop(list(running))

    while running or (queue and not stopping):
        try:
            while queue and len(running) < pool.workers and not stopping:
                r = queue.pop(0)
                r.status = "running"
                running[pool.submit(r.spec.as_dict(), opts, command_line, force)] = r
                write()
            for handle, outcome in pool.wait_any(list(running), timeout=1.0):
                r = running.pop(handle)
                r.status, r.error = outcome.get("status", "failed"), outcome.get("error", "")
                r.summary = {k: outcome[k] for k in ("iterations", "final_J", "eval_episodes", "params", "splits",
                                                     "wall_time_s", "resumed") if k in outcome}
                progress.run_finished(r)
                if outcome.get("write_error"):
                    stop_for(f"{r.spec.path.name}: {r.error}")
                write()
            progress.bar(len(running))
        except KeyboardInterrupt:
            if stopping:  # a second Ctrl-C: stop now (records stay readable and resumable)
                for r in running.values():
                    r.status, r.error = "interrupted", "stopped at once by a second Ctrl-C"
                write()
                return "now", disk[0] if disk else None
            stopping = True
            _say(progress.stream, False, "\ngaps sweep: stopping: the running runs finish their current iteration "
                 "(Ctrl-C again to stop at once); the rest stay pending")
            pool.request_stop(list(running))
    return stopping and not disk, disk[0] if disk else None


class _interrupts_stop:
    """Ctrl-C, SIGTERM and SIGHUP raise KeyboardInterrupt in the sweep (also where the shell
    started it with SIGINT ignored, as for background jobs): the sweep stops cleanly."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    signum: int | None = None  # the first one received

    def __enter__(self):
        # (signals reach only the main thread; a sweep run from another thread leaves them alone)
        main = threading.current_thread() is threading.main_thread()
        self.previous = {s: signal.signal(s, self._raise) for s in self.SIGNALS} if main else {}

    def __exit__(self, *exc):
        for s, handler in self.previous.items():
            signal.signal(s, handler)

    def _raise(self, signum, frame):
        if self.signum is None:
            self.signum = signum
        raise KeyboardInterrupt


def _check_directory(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-check-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise SweepError(f"cannot write in {out}: {e.strerror or e}") from None


def _say(stream, quiet: bool, text: str) -> None:
    if not quiet:
        print(text, file=stream, flush=True)
