"""Live views: a Rerun viewer that receives a run while it is being made.

`LiveViewer` starts the viewer as a process of the `rerun` executable, listening on 127.0.0.1
only: the native viewer (`rerun --port P`, needs a display), or the web viewer, i.e. the page
server and a gRPC proxy that keeps what it received for every page that connects later
(`rerun --serve-web --web-viewer-port W --port P`). Writers stream to its gRPC URL
(`recorders.rerun_rrd.RrdWriter(live=url)`): `gaps train --live/--live-web` from the training's
writer process, `gaps sweep --live-web` from every run, `follow` from a record on disk.

`follow` streams a record that another process is writing (`recorders.mcap_reader.RecordFollower`):
from its start, each iteration once it is complete in the file, through the same stages as
every view (`ViewFrames` -> `RrdWriter`, no file written). It outlives the writer: when the
record is finished, or stops growing without a footer and no process holds it any more (a
crash), it says so and keeps the view until Ctrl-C; a resume that replaces the file is followed on.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from urllib.parse import quote

from gaps.events import IterationDone, RunFinished, RunStarted

from .mcap_reader import RecordFollower, RecordingError
from .rerun_recorder import ViewFrames, live_metadata
from .rerun_rrd import RrdWriter
from .rerun_view import (DEFAULT_WEB_PORT, ViewError, _die_with_parent, _port, has_display, rerun_cli,
                          start_process)

DEFAULT_GRPC_PORT = 9876  # Rerun's own default
READY_TIMEOUT = 60.0  # seconds the viewer may take to accept connections
SERVER_MEMORY = "25%"  # what the web viewer's gRPC proxy keeps for pages that connect later (then: the oldest is dropped)


def grpc_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def live_page(web_port: int, grpc_port: int) -> str:
    """The web viewer page, connected to the gRPC proxy."""
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url(grpc_port), safe='')}"


def _background_server() -> None:
    """In the web viewer's server process: it ends with gaps, and yields the CPU to training (niced)."""
    _die_with_parent()
    try:
        os.nice(10)
    except OSError:
        pass


class LiveViewer:
    """A viewer process on 127.0.0.1 that recordings are streamed to (see the module doc).

    web=False: the native viewer; it is its own session (Ctrl-C in the terminal stops training,
    not the window) and stays open after gaps exits. web=True: the page server and gRPC proxy,
    which end with gaps (`stop()`, or gaps dying)."""

    def __init__(self, *, web: bool, web_port: int | None = None, grpc_port: int | None = None) -> None:
        if not web and not has_display():
            raise ViewError("no display (DISPLAY / WAYLAND_DISPLAY unset) for the native viewer")
        self.web = web
        self.grpc_port = _port(grpc_port, DEFAULT_GRPC_PORT, "the live view's gRPC server", "--grpc-port")
        self.web_port = _port(web_port, DEFAULT_WEB_PORT, "web viewer") if web else None
        self.url = grpc_url(self.grpc_port)
        self.page = live_page(self.web_port, self.grpc_port) if web else None
        self._log = tempfile.TemporaryFile()  # its messages (never a pipe nobody reads: it would block on it)
        if web:
            command = [rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(self.web_port),
                       "--port", str(self.grpc_port), "--server-memory-limit", SERVER_MEMORY]
            self.process = start_process(command, stdout=subprocess.DEVNULL, stderr=self._log,
                                         preexec_fn=_background_server if sys.platform.startswith("linux") else None)
        else:
            command = [rerun_cli(), "--bind", "127.0.0.1", "--port", str(self.grpc_port), "--expect-data-soon",
                       "--hide-welcome-screen"]
            self.process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=self._log,
                                            start_new_session=True)
        self._wait_ready()

    def messages(self) -> str:
        """The last lines the viewer process wrote."""
        self._log.seek(0)
        return self._log.read().decode(errors="replace").strip()[-500:]

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                err = self.messages()
                raise ViewError(f"the rerun viewer exited with {self.process.returncode}{': ' + err if err else ''}")
            try:
                with socket.create_connection(("127.0.0.1", self.grpc_port), timeout=1.0):
                    return
            except OSError:
                time.sleep(0.1)
        self.stop()
        raise ViewError(f"the rerun viewer did not listen on 127.0.0.1:{self.grpc_port} within {READY_TIMEOUT:.0f} s")

    def running(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> None:
        """End the web viewer's servers (the native viewer is the user's to close)."""
        if self.web and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


STALL_SECONDS = 10.0  # a record that grows no more for this long, with no writer holding it: its writer ended


def follow(mcap: str | Path, viewer: LiveViewer, *, stream=None, poll_seconds: float = 0.2,
           progress_seconds: float = 10.0, stop_after: float | None = None, stall_seconds: float = STALL_SECONDS,
           until_finished: bool = False) -> int:
    """Stream the record `mcap` to `viewer` as it grows, until Ctrl-C (or `stop_after` seconds, or with
    `until_finished` once the run has finished or its writer ended). Returns an exit code."""
    stream = sys.stderr if stream is None else stream

    def say(text: str) -> None:
        print(f"gaps view: {text}", file=stream, flush=True)

    path = Path(mcap)
    follower = RecordFollower(path)
    writer = frames = None
    t0 = last_progress = last_growth = time.monotonic()
    said_waiting = said_end = False
    replaced, records = 0, 1
    try:
        while stop_after is None or time.monotonic() - t0 < stop_after:
            if not follower.exists and not said_waiting:
                say(f"waiting for {path} to appear (Ctrl-C stops)")
                said_waiting = True
            try:
                events = follower.poll()
            except RecordingError as e:
                if writer is None:  # nothing was shown: no view to keep
                    say(f"error: {e}")
                    return 2
                say(f"error: {e}; the view keeps what it had (Ctrl-C stops)")
                return _hold(viewer, stop_after, t0, 2)
            if follower.records != records:  # another run at that path: a new recording, from its start
                records, replaced = follower.records, follower.replaced
                say(f"{path} was replaced by another record (not a continuation of the one followed); following "
                    "it from its start as a new recording")
                if writer is not None:
                    writer.close()
                writer = frames = None
                said_end = False
            elif follower.replaced != replaced:
                replaced = follower.replaced
                say(f"{path} was replaced by a continued record (a resume); following it from iteration "
                    f"{follower.iterations}")
                said_end = False
            for e in events:
                if isinstance(e, RunStarted) and writer is None:
                    metadata = follower.metadata or live_metadata([])
                    # (a recording of its own per record: two runs of one command would otherwise get one id)
                    writer = RrdWriter(None, metadata=metadata, live=viewer.url,
                                       recording_id=recording_id_of(follower.identity))
                    frames = ViewFrames(writer.frame)
                    c = e.config
                    say(f"following {path}: {c.algo} on {c.env}, seed {c.seed}, {c.iterations} iterations")
                if frames is not None:
                    frames.record(e)
                if isinstance(e, RunFinished):
                    say(f"the run finished ({e.reason}) after {e.iterations} iterations; the view stays (Ctrl-C stops)")
                    said_end = True
            if said_end and until_finished:
                return 0
            now = time.monotonic()
            if events:
                last_growth = now
            if any(isinstance(e, IterationDone) for e in events) and now - last_progress >= progress_seconds:
                last_progress = now
                say(f"{follower.iterations} iterations streamed")
            if not said_end and writer is not None and not events and now - last_growth >= stall_seconds \
                    and follower.writer_alive() is False and not follower.finished:
                say(f"{path} stopped after {follower.iterations} complete iterations, without its end, and no process "
                    "holds it: its writer ended (killed or crashed). The view stays; still watching the file "
                    "(Ctrl-C stops)")
                said_end = True
            if not viewer.running():
                say(f"the viewer exited ({viewer.process.returncode}){': ' + viewer.messages()[-200:] if viewer.web else ''}")
                return 0
            time.sleep(poll_seconds)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        follower.close()
        if writer is not None:
            writer.close()


def recording_id_of(identity: str) -> str | None:
    """The live recording's id for the record `identity` (None: the writer's own, from the config)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "gaps-record:" + identity)) if identity else None


def _hold(viewer: LiveViewer, stop_after: float | None, t0: float, code: int) -> int:
    """Keep the viewer until Ctrl-C (or the end of `stop_after`, or the viewer closed)."""
    try:
        while (stop_after is None or time.monotonic() - t0 < stop_after) and viewer.running():
            time.sleep(0.2)
    except KeyboardInterrupt:
        return 130
    return code
