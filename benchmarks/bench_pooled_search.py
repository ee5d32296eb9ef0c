"""Cost of a pooled split search (issue 22): K = 10 batches of the convergence window against one.

    .venv/bin/python benchmarks/bench_pooled_search.py [--repeats R] [--rounds N]

The searches are real ones: a GAPS run (lqr1d, N=100, H=10, Adam 0.01, inner-product test) is
trained up to its first expansion attempt with --split-window 10, and that attempt's search is
timed on the data the run had -- its own batch (the single-batch search of the paper) and the
window's 10 batches (the pooled search). Both times include everything a search adds to its
iteration: for the single batch the rounding scales of the zero rule and the 50-candidate
search; for the pooled one also the importance weights, the ESS of every window length and the
pooled, importance-weighted gradient terms of the region (once per attempt; an attempt with
several searches shares them, so this is the costliest case). The iteration's own gradient
estimate is the same either way and is subtracted (`gradient only`).

Measured side by side: the two are alternated round by round (medians of R calls per round,
median over rounds), so machine load affects both alike. Target: pooled <= 3x the single search.
Also printed for scale: the same for Minigolf (preset, N=100, H=200, the first attempt of a run).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as the targets say; must precede the numpy import

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from gaps import Config, ListRecorder, train  # noqa: E402
from gaps.events import IterationDone, RunStarted, SplitSearched  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.pooling import WindowBatch, pool_window  # noqa: E402
from gaps.split_search import evaluate_candidates  # noqa: E402
from gaps.train import split_test_settings  # noqa: E402
from replay.run import rebuild_policy  # noqa: E402

TARGET = 3.0


def first_attempt(config: Config):
    """The events of a run up to its first split search: (its search, the window's IterationDone)."""
    config = config.resolved()
    live = ListRecorder()
    for iterations in (30, 100, 300, 1000):
        live = ListRecorder()
        train(Config(**{**config.to_dict(), "iterations": iterations, "eval_episodes": 0}), live)
        if live.of(SplitSearched):
            break
    search = live.of(SplitSearched)[0]
    done = {e.iteration: e for e in live.of(IterationDone)}
    window = [done[j] for j in search.result.pool.iterations]
    started = live.of(RunStarted)[0]  # (the first attempt is in the first epoch: the initial partition)
    return config, search, window, rebuild_policy(started, window[-1].params_before, started.partition)


def timed(fn, calls: int) -> float:
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(name: str, config: Config, repeats: int, rounds: int) -> float:
    c, search, window, policy = first_attempt(config)
    r, own = search.result, window[-1]
    settings = split_test_settings(c)
    p = policy.params_per_region
    b = own.batch
    scores = policy.step_scores(b.states[:, :-1], b.actions, b.regions)
    earlier = [WindowBatch(e.iteration, e.batch, e.params_before) for e in window[:-1]]

    def gradient():
        return estimate_gradient(scores, b.rewards, b.alive, c.gamma, c.estimator, c.baseline, settings.baseline_form)

    def single():
        evaluate_candidates(b, gradient(), r.region, p, r.axis, r.candidate_steps, settings)

    def pooled():
        pool = pool_window(policy, own.iteration, b, earlier, c.split_window, c.split_ess_floor, c.gamma, c.estimator,
                           c.baseline, settings.baseline_form)
        evaluate_candidates(b, gradient(), r.region, p, r.axis, r.candidate_steps, settings, pool)

    for fn in (gradient, single, pooled):
        fn()  # warm-up (imports, caches)
    rows = {"gradient only": [], "single batch": [], "pooled": []}
    for _ in range(rounds):
        rows["gradient only"].append(timed(gradient, repeats))
        rows["single batch"].append(timed(single, repeats))
        rows["pooled"].append(timed(pooled, repeats))
    base = statistics.median(rows["gradient only"])
    t_single = statistics.median(rows["single batch"]) - base
    t_pooled = statistics.median(rows["pooled"]) - base
    ratios = [(q - g) / (s - g) for g, s, q in zip(rows["gradient only"], rows["single batch"], rows["pooled"])]
    ratio = t_pooled / t_single
    print(f"\n{name}: search at iteration {own.iteration}, {len(r.thresholds)} candidates, pooled iterations "
          f"{int(r.pool.iterations[0])}..{int(r.pool.iterations[-1])} ({r.pool.trajectories} trajectories, "
          f"ESS {r.pool.ess:.1f})")
    print(f"   gradient estimate (subtracted)   {base * 1e3:7.3f} ms")
    print(f"   single-batch search              {t_single * 1e3:7.3f} ms   (anchor)")
    print(f"   pooled search, K = {c.split_window:<3d}          {t_pooled * 1e3:7.3f} ms   x{ratio:.2f} "
          f"(rounds x{min(ratios):.2f}-x{max(ratios):.2f}); target <= x{TARGET:g}: {'met' if ratio <= TARGET else 'NOT met'}")
    return ratio


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=101, help="calls per round (median)")
    parser.add_argument("--rounds", type=int, default=7, help="alternated rounds (median)")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} (2-core machine)")
    common = dict(algo="gaps", split_test="inner-product", split_window=10, seed=0)
    measure("lqr1d, N=100, H=10 (Adam 0.01)", Config(env="lqr1d", optimizer="adam", step_size=0.01, **common),
            args.repeats, args.rounds)
    measure("minigolf preset, N=100, H=200", Config(env="minigolf", **common), max(5, args.repeats // 10), args.rounds)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
