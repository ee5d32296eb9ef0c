"""End the processes of a local Ray instance once the sweep that started it is gone.

Ray's node processes (gcs_server, raylet, monitors) die with the process that started them
(PR_SET_PDEATHSIG), but what the raylet starts -- its agents (ray::DashboardAgent,
ray::RuntimeEnvAgent) and its workers -- notice only later: after a kill -9 of the sweep the
agents lived on for 35-80 s. `Reaper.start(roots)` starts a small process in a session of its
own that follows the processes under `roots` (Ray's node processes: what `ray.init` started)
while the sweep lives; when its stdin closes -- the sweep ended, or was killed and the kernel
closed the pipe -- it ends every process of that tree still running (SIGTERM, then SIGKILL
1 s later). A process is known by its pid and start time, so a pid used again by another
process is never touched. Linux only (it reads /proc); elsewhere nothing is started.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

PROC = "/proc"


def process_table() -> dict[int, tuple[int, int]]:
    """pid -> (parent pid, start time in clock ticks since boot), from /proc/PID/stat."""
    table = {}
    if not os.path.isdir(f"{PROC}/self"):
        return table
    for name in os.listdir(PROC):
        if not name.isdigit():
            continue
        try:
            with open(f"{PROC}/{name}/stat", "rb") as f:
                data = f.read()
        except OSError:  # (it ended meanwhile)
            continue
        fields = data[data.rindex(b")") + 2:].split()  # after "pid (comm) ": state, ppid, ... starttime
        table[int(name)] = (int(fields[1]), int(fields[19]))
    return table


def children(pid: int) -> set[int]:
    return {p for p, (parent, _) in process_table().items() if parent == pid}


class Reaper:
    """The watching process (see the module doc); `stop()` after `ray.shutdown()`."""

    def __init__(self, process: subprocess.Popen | None) -> None:
        self.process = process

    @classmethod
    def start(cls, roots: set[int]) -> "Reaper":
        if not roots or not os.path.isdir(f"{PROC}/self"):
            return cls(None)
        # (this file alone, isolated: the standard library is all it needs, not the replay package)
        process = subprocess.Popen([sys.executable, "-I", os.path.abspath(__file__), *map(str, sorted(roots))],
                                   stdin=subprocess.PIPE, start_new_session=True)
        return cls(process)

    def stop(self, timeout: float = 10.0) -> None:
        """Close its stdin (it ends what is left of the tree) and wait for it."""
        if self.process is None:
            return
        self.process.stdin.close()
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:  # pragma: no cover
            self.process.kill()
            self.process.wait()
        self.process = None


def follow(roots: set[int], every: float = 0.5) -> dict[int, int]:
    """Follow the tree under `roots` until stdin closes; returns it (pid -> start time)."""
    table = process_table()
    tree = {pid: table[pid][1] for pid in roots if pid in table}
    while True:
        readable, _, _ = select.select([sys.stdin.buffer], [], [], every)
        table = process_table()
        grew = True
        while grew:  # (a child of a child started between two looks is found in one)
            grew = False
            for pid, (parent, started) in table.items():
                if pid not in tree and parent in tree and table[parent][1] == tree[parent]:
                    tree[pid] = started
                    grew = True
        if readable and not os.read(sys.stdin.fileno(), 4096):
            return tree


def end(tree: dict[int, int], grace: float = 1.0) -> list[int]:
    """SIGTERM every process of `tree` still running (same pid and start time), SIGKILL after `grace`."""
    def running() -> list[int]:
        table = process_table()
        return [pid for pid, started in tree.items() if pid in table and table[pid][1] == started
                and pid != os.getpid()]

    ended = running()
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in running():
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.monotonic() + grace
        while running() and time.monotonic() < deadline:
            time.sleep(0.05)
    return ended


def main(argv: list[str]) -> int:
    for sig in (signal.SIGINT, signal.SIGHUP):  # (the sweep's Ctrl-C or closed terminal: it shuts Ray down itself)
        signal.signal(sig, signal.SIG_IGN)
    end(follow({int(a) for a in argv}))
    return 0


if __name__ == "__main__":  # pragma: no cover - run by Reaper.start
    sys.exit(main(sys.argv[1:]))
