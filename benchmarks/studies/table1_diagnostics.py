"""Why Table 1 differs from the paper where it does: facts read from the records of a reproduction.

    .venv/bin/python benchmarks/studies/table1_diagnostics.py DIR [DIR ...]

For every record under the folders: how the run ended and why expansion stopped; the best and
final batch J and where the best was; GPOMDP on Minigolf: the gain K over iterations (when it
first went below 0, where every putt clips to the minimum); Gaussian policies on MuJoCo: how
large |theta| became and what share of the last batch's actions (those taken) fell outside the
action box [-1, 1]. Reads only the records.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

import replay


def outside_share(batch) -> float:
    """The share of the action components drawn at steps that were taken (`alive`) that fall
    outside the action box [-1, 1]. (An episode that terminated, Ant's, keeps drawing actions at
    its frozen last state until H; those were never taken.)"""
    return float(np.mean(np.abs(np.asarray(batch.actions)[np.asarray(batch.alive, dtype=bool)]) > 1.0))


def describe(path: Path) -> str:
    with replay.open(path) as run:
        c, s = run.config, run.series()
        J = s["J"]
        if not len(J):
            return f"{path.name}: no complete iteration"
        best = int(np.argmax(J))
        ev = run.evaluation
        parts = [f"{path.name}: {run.n_iterations}/{c.iterations} iterations, {c.optimizer} {c.step_size:g}",
                 f"batch J best {J[best]:.4g} at iteration {best}, last-10 {J[-10:].mean():.4g}",
                 f"evaluation {ev.J:.4g}" if ev else "no evaluation"]
        if c.algo == "gaps":
            stopped = run.finished.expansion_stopped if run.finished else "?"
            parts.append(f"{len(run.splits)} splits at {run.expansions[:8]}{'...' if len(run.splits) > 8 else ''}; "
                         f"expansion stopped: {stopped or 'no'}")
        if c.env == "minigolf" and c.algo == "gpomdp":
            K = np.array([run.params_at(k)[0] for k in range(run.n_iterations + 1)])
            below = np.flatnonzero(K < 0)
            parts.append(f"K: max {K.max():.3g} at iteration {int(np.argmax(K))}, final {K[-1]:.3g}, first below 0 at "
                         f"iteration {int(below[0]) if len(below) else 'never'} (K < 0: every putt clips to 1e-5), "
                         f"K < 0 at {len(below) / len(K):.0%} of iterations")
        if c.env in ("swimmer", "halfcheetah", "ant"):
            theta = run.params_at(run.n_iterations)
            last = run.iteration(run.n_iterations - 1)
            outside = (f"{100 * outside_share(last.batch):.0f}%" if last.batch is not None
                       else "not recorded (--record-batches searches keeps only the batches of split searches)")
            parts.append(f"max |theta| {np.abs(theta).max():.3g}; actions outside [-1, 1] in the last batch: {outside}")
        return "; ".join(parts)


def main() -> None:
    for folder in sys.argv[1:]:
        for path in sorted(Path(folder).glob("*.mcap")):
            print(describe(path), flush=True)


if __name__ == "__main__":
    main()
