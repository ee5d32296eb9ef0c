"""`gaps replay to-rerun` and `gaps view`: the Rerun view of a recorded run.

`to_rerun` rebuilds the .rrd from an MCAP record by feeding the events that
`recorders.mcap_reader.read_recording` gives back to the same `RerunRecorder` that `gaps train`
uses live, so the two files hold the same data. `view` opens the Rerun viewer on a run: the
native viewer when a display exists, or (`web=True`) the web viewer served on 127.0.0.1 only,
with the URL printed. Both read files only; nothing is fetched from the network.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from urllib.parse import quote

from .mcap_reader import read_recording
from .rerun_recorder import RecordingExists, RerunRecorder, rerun_path_for

DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


class ViewError(RuntimeError):
    """A run cannot be shown; the message is one line for the user."""


def to_rerun(mcap_path: str | os.PathLike, out: str | os.PathLike | None = None, *, force: bool = False,
             **recorder_options) -> Path:
    """Write the Rerun view of the record `mcap_path` to `out` (default: RUN.rrd next to it).

    Raises recorders.mcap_reader.RecordingError for an unreadable record and RecordingExists when
    `out` exists and not `force`. A record cut short (no footer) is converted up to its last
    complete iteration.
    """
    recording = read_recording(mcap_path)
    out = Path(out) if out is not None else rerun_path_for(mcap_path)
    recorder = RerunRecorder(out, force=force, metadata=recording.metadata, **recorder_options)
    try:
        for event in recording.events:
            recorder.record(event)
    finally:
        recorder.close()
    return out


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


def resolve_rrd(run: str | os.PathLike, scratch: str | os.PathLike | None = None) -> Path:
    """The .rrd to show for RUN: RUN itself (.rrd), RUN.rrd next to RUN.mcap, or a conversion of RUN.mcap into `scratch`."""
    path = Path(run)
    candidates = [path] if path.suffix == ".rrd" else [rerun_path_for(path), Path(str(path) + ".rrd")]
    for c in candidates:
        if c.is_file():
            return c
    mcap = path if path.suffix == ".mcap" else path.with_name(path.name + ".mcap")
    if not mcap.is_file():
        if path.suffix == ".mcap" and path.is_file():
            mcap = path
        else:
            raise ViewError(f"{run}: no such .rrd or .mcap file")
    if scratch is None:
        raise ViewError(f"{mcap} has no .rrd next to it (make one with `gaps replay to-rerun {mcap}`)")
    return to_rerun(mcap, Path(scratch) / (mcap.stem + ".rrd"), force=True)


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


def _port(asked: int | None, default: int, what: str) -> int:
    """The port asked for (an error if it is busy), or the default, or a free one."""
    if asked is None:
        return _free_port(default)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", asked))
        except OSError:
            raise ViewError(f"port {asked} on 127.0.0.1 ({what}) is busy; choose another with --port") from None
    return asked


def _die_with_parent() -> None:
    """In the viewer's child process: get SIGTERM when gaps dies, so no server is left behind."""
    try:
        import ctypes
        import signal as _signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, _signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def web_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url={quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy', safe='')}"


def web_command(rrd: Path, web_port: int, grpc_port: int) -> list[str]:
    return [rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
            "--port", str(grpc_port), str(rrd)]


def view(run: str | os.PathLike, *, web: bool = False, web_port: int | None = None, grpc_port: int | None = None,
         stream=None) -> int:
    """Open the viewer on RUN (.rrd, or .mcap converted on the fly); blocks until it exits. Returns an exit code.

    web=False: the native viewer (needs a display: DISPLAY or WAYLAND_DISPLAY on Linux).
    web=True: serves the web viewer and the data on 127.0.0.1 only and prints the URL; Ctrl-C stops it.
    """
    stream = sys.stderr if stream is None else stream
    with tempfile.TemporaryDirectory(prefix="gaps-view-") as scratch:
        try:
            rrd = resolve_rrd(run, scratch)
            if not web:
                if not has_display():
                    raise ViewError("no display (DISPLAY / WAYLAND_DISPLAY unset); use --web to serve the web viewer")
                return subprocess.call([rerun_cli(), str(rrd)])
            wp = _port(web_port, DEFAULT_WEB_PORT, "web viewer")
            gp = _port(grpc_port, DEFAULT_GRPC_PORT, "data")
            command = web_command(rrd, wp, gp)
        except (ViewError, RecordingExists) as e:
            print(f"gaps view: error: {e}", file=stream)
            return 2
        print(f"gaps view: serving {rrd} on 127.0.0.1; open {web_url(wp, gp)}  (Ctrl-C stops)", file=stream, flush=True)
        preexec = _die_with_parent if sys.platform.startswith("linux") else None
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   preexec_fn=preexec)
        try:
            _, err = process.communicate()
        except KeyboardInterrupt:
            process.terminate()
            process.wait(timeout=10)
            return 130
        if process.returncode:
            print(f"gaps view: the rerun viewer exited with {process.returncode}: {err.strip()[-500:]}", file=stream)
        return process.returncode
