"""Reading recordings back: rebuild policies, re-check split decisions, what-if, diff.

    import replay
    run = replay.open("recordings/sample-lqr1d-gaps.mcap")
    run.policy_at(epoch=1), run.batch(10), run.searches
    replay.recheck(run).ok

See docs/replay.md.
"""

from . import _startup  # noqa: F401 - first: a Ctrl-C during the command's start-up prints no traceback
import gaps  # noqa: F401, E402 - before numpy loads: pins its CPU-dependent kernels (gaps.cpu_dispatch)
from .diff import diff
from .evaluation import PolicyEvaluation, evaluate
from .recheck import recheck
from .run import Epoch, Run, open_run, rebuild_policy
from .whatif import plot_whatif, whatif

open = open_run  # noqa: A001 - `replay.open(path)` reads as intended

__all__ = ["Epoch", "PolicyEvaluation", "Run", "diff", "evaluate", "open", "open_run", "plot_whatif", "rebuild_policy", "recheck", "whatif"]
