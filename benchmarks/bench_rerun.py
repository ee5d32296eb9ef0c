"""Cost of the Rerun view (recorders.rerun_recorder) per iteration, and the .rrd size per iteration.

    .venv/bin/python benchmarks/bench_rerun.py [--iterations 1000] [--ant-iterations 100] [--repeats 3]

1. lqr1d GAPS, `gaps.train` defaults (1000 iterations, N=100, H=10): training wall time without
   a recorder and with the Rerun recorder (median of --repeats, alternated), the time spent
   inside the recorder's record()/close() calls, and the .rrd bytes per iteration.
2. MuJoCo-Ant-size synthetic iterations (N=100, H=200, dS=27, dA=8, 16 regions; states are
   smooth random walks, as in bench_record.py): time in record()/close() per iteration, against
   (a) the numpy part of a GAPS iteration on such a batch (scores + GPOMDP gradient; no
   simulation, so a lower bound on training time) and (b) that plus the simulation time of
   N*H Ant steps at the REFERENCE.md anchor (mujoco.batch, 2 threads: 11.5k steps/s).
The one-time cost of importing rerun (and pyarrow/pandas) is printed separately.
Target (issue 5): logging overhead <= 10% of training wall time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

t_import = time.perf_counter()
import rerun  # noqa: E402,F401
import pyarrow as pa  # noqa: E402
import numpy as np  # noqa: E402

pa.array(np.arange(3))  # pyarrow's first numpy conversion imports pandas when it is installed
IMPORT_SECONDS = time.perf_counter() - t_import

from bench_record import ant_sized_events  # noqa: E402
from gaps import Config, ListRecorder, train  # noqa: E402
from gaps.events import RunFinished  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.partition import Partition  # noqa: E402
from gaps.policies import GaussianMean, PiecewisePolicy  # noqa: E402
from recorders.rerun_recorder import RerunRecorder  # noqa: E402

ANT_STEPS_PER_SECOND = 11_500  # REFERENCE.md: mujoco.batch.Batch, closed loop, 2 threads, Ant


class Timed:
    """Wraps a recorder and adds up the time spent in it."""

    def __init__(self, inner) -> None:
        self.inner, self.seconds = inner, 0.0

    def record(self, event) -> None:
        t = time.perf_counter()
        self.inner.record(event)
        self.seconds += time.perf_counter() - t

    def close(self) -> None:
        t = time.perf_counter()
        self.inner.close()
        self.seconds += time.perf_counter() - t


def lqr(iterations: int, repeats: int, folder: str) -> None:
    config = Config(env="lqr1d", algo="gaps", seed=0, iterations=iterations)
    train(Config(env="lqr1d", algo="gaps", seed=0, iterations=20), RerunRecorder(os.path.join(folder, "warm.rrd"), metadata={}))
    bare, with_rerun, inside, size = [], [], [], 0
    for r in range(repeats):
        t = time.perf_counter()
        train(config)
        bare.append(time.perf_counter() - t)
        path = os.path.join(folder, f"lqr-{r}.rrd")
        rec = Timed(RerunRecorder(path, metadata={}))
        t = time.perf_counter()
        train(config, rec)
        rec.close()
        with_rerun.append(time.perf_counter() - t)
        inside.append(rec.seconds)
        size = os.path.getsize(path)
    b, w, i = statistics.median(bare), statistics.median(with_rerun), statistics.median(inside)
    print(f"lqr1d GAPS, {iterations} iterations (N=100, H=10), median of {repeats}:")
    print(f"  training alone            {b:8.3f} s  ({b / iterations * 1e3:.3f} ms/iteration)")
    print(f"  training + Rerun recorder {w:8.3f} s  -> wall-time overhead {(w - b) / b:6.1%}")
    print(f"  time inside the recorder  {i:8.3f} s  ({i / iterations * 1e6:.0f} us/iteration) -> {i / b:6.1%} of training")
    print(f"  .rrd size                 {size / 1e6:8.3f} MB  ({size / iterations / 1e3:.2f} kB/iteration)")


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
    path = os.path.join(folder, "ant.rrd")
    rec = Timed(RerunRecorder(path, metadata={}))
    for e in events:
        rec.record(e)
    rec.close()
    per_it = rec.seconds / iterations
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
    print(f"  time inside the recorder  {per_it * 1e3:8.3f} ms/iteration")
    print(f"  GAPS numpy compute alone  {c * 1e3:8.3f} ms/iteration -> overhead {per_it / c:6.1%} (lower bound of training time)")
    print(f"  + Ant simulation anchor   {(c + sim) * 1e3:8.1f} ms/iteration -> overhead {per_it / (c + sim):6.2%}")
    print(f"  .rrd size                 {size / 1e6:8.3f} MB  ({size / iterations / 1e3:.2f} kB/iteration; "
          f"1000 iterations ~ {size / iterations * 1000 / 1e6:.0f} MB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--ant-iterations", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"one-time: import rerun + pyarrow (+ pandas if installed): {IMPORT_SECONDS:.2f} s")
    lqr_events = ListRecorder()
    train(Config(env="lqr1d", algo="gaps", iterations=2, seed=0), lqr_events)
    start = [e for e in lqr_events.events if not isinstance(e, RunFinished)][0]
    with tempfile.TemporaryDirectory() as folder:
        lqr(args.iterations, args.repeats, folder)
        ant(args.ant_iterations, folder, start)


if __name__ == "__main__":
    main()
