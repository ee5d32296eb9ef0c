"""A quiet Ctrl-C during the `gaps` command's start-up (its imports take a second or two).

`replay/__init__.py` imports this module first. Only when this process is the `gaps` command
(the console script or `python -m replay.cli`): an uncaught KeyboardInterrupt then prints one
line instead of a traceback, and Python still exits by SIGINT (status 130) as any interrupted
command does. Once `replay.cli.main` runs, it handles Ctrl-C itself; library users (notebooks,
scripts that import `replay`) keep their tracebacks.
"""

from __future__ import annotations

import os
import sys


def _quiet_interrupt(kind, value, tb, _previous=sys.excepthook) -> None:
    if issubclass(kind, KeyboardInterrupt):
        sys.stderr.write("\ngaps: interrupted\n")
        return
    _previous(kind, value, tb)


def is_gaps_command() -> bool:
    argv = getattr(sys, "orig_argv", sys.argv)
    return os.path.basename(sys.argv[0]) in ("gaps", "gaps.exe") or list(argv[1:3]) == ["-m", "replay.cli"]


if is_gaps_command():
    sys.excepthook = _quiet_interrupt
