"""`gaps replay to-rerun` and `gaps view`: the Rerun view of a recorded run.

`to_rerun` rebuilds the .rrd from an MCAP record by feeding the events that
`recorders.mcap_reader.read_recording` gives back to the same `RerunRecorder` that `gaps train`
uses live, so the two files hold the same data. `view` opens the Rerun viewer on a run: the
native viewer when a display exists, or (`web=True`) the web viewer served on 127.0.0.1 only,
with the URL printed: the viewer page comes from the `rerun` executable's static web server and
the .rrd from a small HTTP server here, so the page downloads the file once (no live stream
through a gRPC proxy, which kept the server busy and made the page load slowly). Both read files only; nothing is fetched from the network.
"""

from __future__ import annotations

import http.server
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from urllib.parse import quote

from .mcap_reader import Recording, RecordingError, read_recording, record_state
from .rerun_recorder import RecordingExists, RerunRecorder, rerun_path_for

DEFAULT_WEB_PORT = 9090
DEFAULT_DATA_PORT = 9091


class ViewError(RuntimeError):
    """A run cannot be shown; the message is one line for the user."""


def to_rerun(mcap_path: str | os.PathLike, out: str | os.PathLike | None = None, *, force: bool = False,
             recording: Recording | None = None, **recorder_options) -> Path:
    """Write the Rerun view of the record `mcap_path` to `out` (default: RUN.rrd next to it).

    Raises recorders.mcap_reader.RecordingError for an unreadable record and RecordingExists when
    `out` exists and not `force`. A record cut short (no footer) is converted up to its last
    complete iteration. `recording`: the record already read (`read_recording(mcap_path)`).
    """
    recording = recording if recording is not None else read_recording(mcap_path)
    out = Path(out) if out is not None else rerun_path_for(mcap_path)
    recorder = RerunRecorder(out, force=force, metadata=recording.metadata, record_identity=recording.identity,
                             **recorder_options)
    try:
        for event in recording.events:
            recorder.record(event)
    except BaseException:
        recorder.discard()  # a view is written whole or not at all
        raise
    recorder.close()
    return out


RRD_FOOTER_MAGIC = b"RRF2FOOT"  # how a complete .rrd of rerun-sdk 0.41 ends (then a 4-byte version)


def rrd_is_complete(path: str | os.PathLike) -> bool:
    """The .rrd ends with Rerun's footer (a file cut by a crash does not)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 12:
                return False
            f.seek(-12, os.SEEK_END)
            return f.read(8) == RRD_FOOTER_MAGIC
    except OSError:
        return False


def view_state(rrd: str | os.PathLike) -> tuple[str, int] | None:
    """(record identity, iterations) a complete .rrd says it was built from (its `view` property), or
    None when it does not say (a view written before views said so)."""
    import rerun.chunk as rc  # noqa: PLC0415 - reading a .rrd back needs the SDK's reader

    try:
        chunks = rc.RrdReader(Path(rrd)).store().stream().filter(content="/__properties/view").to_chunks()
    except (OSError, ValueError, RuntimeError):
        return None
    for chunk in chunks:
        for row in chunk.to_record_batch().to_pylist():
            record, iterations = row.get("gaps.View:record"), row.get("gaps.View:iterations")
            if record and iterations:
                return str(record[0]), int(iterations[0])
    return None


def stale_reason(rrd: Path, mcap: Path, state: tuple[str, int] | None = None) -> str:
    """Why `rrd` does not show the record `mcap` as it is now ("" when it does): judged by content --
    which record the view was built from and up to which iteration -- never by the files' times.
    `state`: the record's (identity, complete iterations), if already known."""
    if not rrd_is_complete(rrd):
        return "is incomplete (cut short)"
    shown = view_state(rrd)
    if shown is None:
        return "does not say which record it shows (written by an older version)"
    identity, iterations = state if state is not None else record_state(mcap)[:2]
    if shown[0] != identity:
        return f"was built from another record than {mcap}"
    if shown[1] != iterations:
        return f"shows {shown[1]} iterations; the record now holds {iterations}"
    return ""


def rerun_cli() -> str:
    """The `rerun` executable shipped in the rerun-sdk wheel."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    sibling = Path(sys.executable).parent / "rerun"
    if sibling.is_file():
        return str(sibling)
    raise ViewError("the rerun executable was not found (is rerun-sdk installed?)")


def _record_of(path: Path) -> Path | None:
    """The MCAP record RUN.mcap that RUN (a .rrd, a .mcap or the stem) refers to, if it exists."""
    if path.suffix == ".mcap":
        return path if path.is_file() else None
    for candidate in (path.with_suffix(".mcap"), path.with_name(path.name + ".mcap")):
        if candidate.is_file():
            return candidate
    return None


def resolve_rrd(run: str | os.PathLike, scratch: str | os.PathLike | None = None, notes: list | None = None) -> Path:
    """The .rrd to show for RUN: RUN itself (.rrd), RUN.rrd next to RUN.mcap, or a conversion of RUN.mcap into `scratch`.

    A .rrd that shows its record as it is (the same record, every iteration) is shown as it is; one
    that is incomplete (a crash), behind its record (a run still going, a resumed record) or built
    from another record is not: the view is rebuilt from the record instead, and `notes` says why.
    """
    path = Path(run)
    mcap = _record_of(path if path.suffix != ".rrd" else path.with_suffix(""))
    candidates = [path] if path.suffix == ".rrd" else [rerun_path_for(path), Path(str(path) + ".rrd")]
    recording = None
    for c in candidates:
        if c.is_file():
            if mcap is None:
                return c  # a .rrd without a record beside it: shown as it is
            try:
                identity, iterations, recording = record_state(mcap)
            except RecordingError as e:  # the view may be all that is left to look at
                if notes is not None:
                    notes.append(f"{mcap} cannot be read ({e}); showing {c} as it is")
                return c
            reason = stale_reason(c, mcap, (identity, iterations))
            if not reason:
                return c
            if scratch is None:
                raise ViewError(f"{c} {reason}; rebuild it with `gaps replay to-rerun {mcap} --force`")
            if notes is not None:
                notes.append(f"{c} {reason}; showing a view rebuilt from {mcap}")
            break
    if mcap is None:
        raise ViewError(f"{run}: no such .rrd or .mcap file")
    if scratch is None:
        raise ViewError(f"{mcap} has no .rrd next to it (make one with `gaps replay to-rerun {mcap}`)")
    if notes is not None and not any(c.is_file() for c in candidates):
        notes.append(f"{mcap} has no .rrd beside it; showing a view built from the record")
    return to_rerun(mcap, Path(scratch) / (mcap.stem + ".rrd"), force=True, recording=recording)


def has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _free_port(preferred: int) -> int:
    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise ViewError("no free TCP port on 127.0.0.1")


def _port(asked: int | None, default: int, what: str, flag: str = "--port") -> int:
    """The port asked for (an error if it is busy), or the default, or a free one."""
    if asked is None:
        return _free_port(default)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", asked))
        except OSError:
            raise ViewError(f"port {asked} on 127.0.0.1 ({what}) is busy; choose another with {flag}") from None
    return asked


def _die_with_parent() -> None:
    """In the viewer's child process: get SIGTERM when gaps dies, so no server is left behind."""
    try:
        import ctypes
        import signal as _signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, _signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def start_process(command: list[str], **popen_options) -> subprocess.Popen:
    """subprocess.Popen(command, ...), with a stop signal (SIGINT, SIGTERM, SIGHUP) that comes while it
    forks taken once it has: with a preexec_fn, Popen runs the fork's Python hooks, and a signal handler
    that runs inside one of them raises a KeyboardInterrupt that Python drops ("Exception ignored in
    _releaseLock"); gaps then waited on for a viewer that never exits. Taken after, the child is
    stopped first, then the signal acts as it would have (KeyboardInterrupt, or the default action)."""
    caught: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, lambda signum, frame: caught.append(signum)) for sig in STOP_SIGNALS} \
        if main else {}
    try:
        process = subprocess.Popen(command, **popen_options)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if not caught:
        return process
    signum, handler = caught[0], previous[caught[0]]
    try:
        if callable(handler):
            handler(signum, None)  # (gaps' handlers raise KeyboardInterrupt)
        elif handler == signal.SIG_DFL:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            _stop(process)
            os.kill(os.getpid(), signum)  # the default action: this process ends
    except BaseException:
        _stop(process)
        raise
    return process


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


class _RrdHandler(http.server.BaseHTTPRequestHandler):
    """Serves one file, read from disk on each request; any other path is 404. Quiet."""

    rrd: Path
    name: str

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        if self.path.split("?")[0] != "/" + self.name:
            self.send_error(404)
            return
        data = self.rrd.read_bytes()
        self.send_response(200)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Access-Control-Allow-Origin", "*")  # the viewer page is on another port of 127.0.0.1
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.write_body(data)

    def write_body(self, data: bytes) -> None:
        self.wfile.write(data)

    def log_message(self, *args) -> None:
        pass


def serve_rrd(rrd: Path, port: int, handler_class: type = _RrdHandler) -> http.server.ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1:`port` that serves the file `rrd` as /<its name> (call shutdown() to stop)."""
    handler = type("Handler", (handler_class,), {"rrd": Path(rrd), "name": quote(Path(rrd).name)})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def data_url(rrd: Path, data_port: int) -> str:
    return f"http://127.0.0.1:{data_port}/{quote(Path(rrd).name)}"


def web_url(web_port: int, data: str) -> str:
    """The viewer page that opens the recording at the HTTP URL `data`."""
    return f"http://127.0.0.1:{web_port}/?url={quote(data, safe='')}"


def web_command(web_port: int, data: str) -> list[str]:
    """The web viewer's static server on 127.0.0.1 (no gRPC proxy: the page fetches `data` itself)."""
    return [rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), data]


def view(run: str | os.PathLike, *, web: bool = False, web_port: int | None = None, data_port: int | None = None,
         stream=None) -> int:
    """Open the viewer on RUN (.rrd, or .mcap converted on the fly); blocks until it exits. Returns an exit code.

    web=False: the native viewer (needs a display: DISPLAY or WAYLAND_DISPLAY on Linux).
    web=True: serves the web viewer and the .rrd file on 127.0.0.1 only and prints the URL; Ctrl-C
    stops both. The page downloads the file once over HTTP and draws it; nothing is streamed, so
    the servers are idle once it has loaded.
    """
    stream = sys.stderr if stream is None else stream
    if not web and not has_display():  # (before any view is rebuilt for a viewer that cannot open)
        print("gaps view: error: no display (DISPLAY / WAYLAND_DISPLAY unset); use --web to serve the web viewer",
              file=stream)
        return 2
    with tempfile.TemporaryDirectory(prefix="gaps-view-") as scratch:
        try:
            notes: list[str] = []
            rrd = resolve_rrd(run, scratch, notes)
            for note in notes:
                print(f"gaps view: {note}", file=stream, flush=True)
            if not web:
                return subprocess.call([rerun_cli(), str(rrd)])
            wp = _port(web_port, DEFAULT_WEB_PORT, "web viewer")
            dp = _port(data_port, DEFAULT_DATA_PORT, "the .rrd file", "--data-port")
            data = data_url(rrd, dp)
            command = web_command(wp, data)
        except (ViewError, RecordingExists, RecordingError) as e:
            print(f"gaps view: error: {e}", file=stream)
            return 2
        except OSError as e:  # e.g. no room to rebuild the view in the temporary folder
            print(f"gaps view: error: {e.filename or run}: {e.strerror or e}", file=stream)
            return 2
        server = serve_rrd(rrd, dp)
        print(f"gaps view: serving {rrd} on 127.0.0.1; open {web_url(wp, data)}  (Ctrl-C stops)", file=stream, flush=True)
        preexec = _die_with_parent if sys.platform.startswith("linux") else None
        try:
            process = start_process(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=preexec)
            try:
                _, err = process.communicate()
            except KeyboardInterrupt:
                process.terminate()
                process.wait(timeout=10)
                return 130
        finally:
            server.shutdown()
            server.server_close()
        if process.returncode:
            print(f"gaps view: the rerun viewer exited with {process.returncode}: {err.strip()[-500:]}", file=stream)
        return process.returncode
