"""Cost of the Rerun view (recorders.rerun_recorder / rerun_rrd): `gaps train` side by side, and per iteration.

    .venv/bin/python benchmarks/bench_rerun.py [--iterations 1000] [--repeats 5] [--ant-iterations 100]

1. The target (issues 12, 13): `gaps train --env lqr1d --algo gaps --iterations 1000` as a user
   runs it, in three variants alternated in one script run -- `--no-record`, `--no-rerun` (MCAP
   only) and the default (MCAP + Rerun) -- each a fresh process (start-up, imports, final
   evaluation included). Medians of --repeats of wall time, and of CPU time (the process and its
   children: the .rrd is written by a child process on the other core). Targets (issue 20), CPU:
   the default <= x1.20 and MCAP only <= x1.10 of `--no-record`.
2. MuJoCo-Ant-size synthetic iterations (N=100, H=200, dS=27, dA=8, 16 regions; states are
   smooth random walks, as in bench_record.py): time in the recorder's record()/close() per
   iteration in the training process, background writer (what `gaps train` does) and in-process
   writer (what `gaps replay to-rerun` does), against the numpy part of a GAPS iteration on such
   a batch and the simulation time of N*H Ant steps at the REFERENCE.md anchor (11.5k steps/s).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

from bench_record import ant_sized_events  # noqa: E402
from gaps import Config, ListRecorder, train  # noqa: E402
from gaps.events import RunFinished  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.partition import Partition  # noqa: E402
from gaps.policies import GaussianMean, PiecewisePolicy  # noqa: E402
from recorders.rerun_recorder import RerunRecorder  # noqa: E402

ANT_STEPS_PER_SECOND = 11_500  # REFERENCE.md: mujoco.batch.Batch, closed loop, 2 threads, Ant
REPO = Path(__file__).resolve().parent.parent


class Timed:
    """Wraps a recorder and adds up the time spent in it."""

    def __init__(self, inner) -> None:
        self.inner, self.seconds, self.closing = inner, 0.0, 0.0

    def record(self, event) -> None:
        t = time.perf_counter()
        if isinstance(event, RunFinished):  # the recorder closes itself at the end of the run
            self.inner.record(event)
            self.closing += time.perf_counter() - t
            return
        self.inner.record(event)
        self.seconds += time.perf_counter() - t

    def close(self) -> None:
        t = time.perf_counter()
        self.inner.close()
        self.closing += time.perf_counter() - t


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def cli(iterations: int, repeats: int, folder: str, baseline: Path | None = None) -> None:
    """The three variants, alternated round by round; with `baseline` (another checkout of the
    project, e.g. the commit before a change) its three too, in the same rounds."""
    variants = {"no recording": ["--no-record"], "MCAP only": ["--no-rerun"], "MCAP + Rerun (default)": []}
    trees = {"this checkout": REPO, **({f"baseline {baseline}": baseline} if baseline else {})}
    base = [sys.executable, "-m", "replay.cli", "train", "--env", "lqr1d", "--algo", "gaps", "--iterations",
            str(iterations), "--seed", "0", "--quiet", "--force"]

    def run(tree: Path, extra: list[str]) -> tuple[float, float]:
        env = {**os.environ, "PYTHONPATH": str(tree)}  # (and cwd: `-m replay.cli` is the tree's)
        out = os.path.join(folder, "run" if tree == REPO else "baseline")
        c0, t0 = children_cpu(), time.perf_counter()
        subprocess.run(base + ["--out", out] + extra, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       cwd=tree, env=env)
        return time.perf_counter() - t0, children_cpu() - c0

    runs = {(t, k): [] for t in trees for k in variants}
    for tree in trees.values():
        run(tree, ["--iterations", "5"])
    load0 = os.getloadavg()[0]
    for _ in range(repeats):
        for t, tree in trees.items():
            for name, extra in variants.items():
                runs[(t, name)].append(run(tree, extra))
    print(f"gaps train --env lqr1d --algo gaps --iterations {iterations}, median of {repeats} alternated rounds "
          f"(load {load0:.2f} -> {os.getloadavg()[0]:.2f}):")
    for t in trees:
        none = runs[(t, "no recording")]
        print(f"  {t}:")
        for k in variants:
            r = runs[(t, k)]
            wall, cpu = statistics.median(x[0] for x in r), statistics.median(x[1] for x in r)
            ratio = statistics.median(a[1] / b[1] for a, b in zip(r, none))
            target = {"MCAP only": " (target <= x1.10)", "MCAP + Rerun (default)": " (target <= x1.20)"}.get(k, "")
            print(f"    {k:24s} wall {wall:6.2f} s   CPU incl. children {cpu:6.2f} s: x{ratio:.3f}{target}; rounds "
                  + ", ".join(f"x{a[1] / b[1]:.2f}" for a, b in zip(r, none)))
    size = os.path.getsize(os.path.join(folder, "run.rrd"))
    print(f"  .rrd size {size / 1e6:.2f} MB ({size / iterations / 1e3:.2f} kB/iteration)")


def ant(iterations: int, folder: str, lqr_events_start) -> None:
    rng = np.random.default_rng(np.random.SeedSequence(0))
    events = ant_sized_events(lqr_events_start, iterations, rng)
    # A RunStarted for a 27-D state, 8-D action piecewise policy with 16 regions (split on random axes).
    partition = Partition.whole_space(27)
    prng = np.random.default_rng(1)
    while partition.n_regions < 16:
        m = int(prng.integers(partition.n_regions))
        axis = int(prng.integers(27))
        low, high = partition.boxes()
        lo, hi = max(low[m, axis], -1.0), min(high[m, axis], 1.0)
        partition = partition.split(m, axis, float(lo + (hi - lo) * prng.uniform(0.3, 0.7)))
    start = events[0]
    from dataclasses import replace

    events[0] = replace(start, state_dim=27, action_dim=8, params_per_region=8, partition=partition,
                        initial_params=np.zeros(16 * 8))
    per_it, closing = {}, {}
    events.append(RunFinished("iterations", iterations, 0, "", np.zeros(16 * 8), partition, 0.0))
    for background in (True, False):
        path = os.path.join(folder, f"ant-{background}.rrd")
        rec = Timed(RerunRecorder(path, metadata={}, background=background))
        for e in events:
            rec.record(e)
        rec.close()
        per_it[background], closing[background] = rec.seconds / iterations, rec.closing
    # The numpy part of one GAPS iteration on such a batch (no simulation).
    policy = PiecewisePolicy(partition, np.zeros((16, 8)), GaussianMean(8, 0.1))
    compute = []
    for e in events[1:6]:
        b = e.batch
        t = time.perf_counter()
        regions = partition.locate(b.states[:, :-1])
        scores = policy.step_scores(b.states[:, :-1], b.actions, regions)
        estimate_gradient(scores, b.rewards, b.alive, 0.995, "gpomdp", "optimal")
        compute.append(time.perf_counter() - t)
    c = statistics.median(compute)
    sim = 100 * 200 / ANT_STEPS_PER_SECOND
    size = os.path.getsize(path)
    print(f"Ant-size synthetic iterations (N=100, H=200, dS=27, dA=8, 16 regions), {iterations} iterations:")
    for background, label in ((True, "background writer"), (False, "in-process writer")):
        t = per_it[background]
        print(f"  recorder, {label:17s} {t * 1e3:8.3f} ms/iteration in the caller -> {t / c:6.1%} of the GAPS numpy "
              f"compute ({c * 1e3:.1f} ms), {t / (c + sim):6.2%} with the Ant simulation anchor ({(c + sim) * 1e3:.0f} ms); "
              f"at the end {closing[background]:.2f} s (the writer catching up: here nothing overlaps it)")
    print(f"  .rrd size                 {size / 1e6:8.3f} MB  ({size / iterations / 1e3:.2f} kB/iteration; "
          f"1000 iterations ~ {size / iterations * 1000 / 1e6:.0f} MB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--ant-iterations", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", type=Path, metavar="DIR", help="another checkout (e.g. `git worktree add DIR "
                        "REV`) measured in the same rounds")
    parser.add_argument("--cli-only", action="store_true", help="only part 1")
    args = parser.parse_args()
    lqr_events = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=2, seed=0), lqr_events)
    start = [e for e in lqr_events.events if not isinstance(e, RunFinished)][0]
    with tempfile.TemporaryDirectory() as folder:
        cli(args.iterations, args.repeats, folder, args.baseline)
        if not args.cli_only:
            ant(args.ant_iterations, folder, start)


if __name__ == "__main__":
    main()
