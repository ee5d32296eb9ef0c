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

Measured side by side: the two are alternated round by round (medians of R calls per round, in
process CPU time, median over rounds), so machine load affects both alike. Target: pooled <= 3x the single search.
The search timed is the run's first whose pool holds all 10 batches. Also printed for scale: the
single-batch search on one batch of K N = 1000 trajectories (what the pooled search's work grows
like), and the same figures for Minigolf (preset with retries, N=100, H=200).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as the targets say; must precede the numpy import

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

from gaps import Config, ListRecorder, train  # noqa: E402
from gaps.envs import make_env  # noqa: E402
from gaps.events import IterationDone, RunStarted, SplitApplied, SplitSearched  # noqa: E402
from gaps.rollout import rollout  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.pooling import WindowBatch, pool_window  # noqa: E402
from gaps.split_search import evaluate_candidates, evaluate_thresholds  # noqa: E402
from gaps.train import ROLLOUT_STREAM, iteration_rng, split_test_settings  # noqa: E402
from replay.run import rebuild_policy  # noqa: E402

TARGET = 3.0


def first_attempt(config: Config):
    """The first split search of a run whose pool holds all K batches, and what it ran on:
    (config, search, the pooled iterations' IterationDone, the searching policy)."""
    config = config.resolved()

    def full(s):
        return len(s.result.pool.iterations) == config.split_window

    for iterations in (30, 100, 300, 1000):
        live = ListRecorder()
        train(Config(**{**config.to_dict(), "iterations": iterations, "eval_episodes": 0}), live)
        if any(full(s) for s in live.of(SplitSearched)):
            break
    search = next(s for s in live.of(SplitSearched) if full(s))
    done = {e.iteration: e for e in live.of(IterationDone)}
    window = [done[j] for j in search.result.pool.iterations]
    started = live.of(RunStarted)[0]
    partition = started.partition
    for e in live.events:  # the partition of the searching iteration's epoch
        if isinstance(e, SplitApplied) and e.iteration < search.iteration:
            partition = e.partition
    return config, search, window, rebuild_policy(started, window[-1].params_before, partition)


def timed(fn, calls: int) -> float:
    """Median process CPU time of one call (CPU time: other processes' share of the cores is not counted)."""
    times = []
    for _ in range(calls):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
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

    # For scale: one batch as large as the pool, drawn by the searching policy, same candidate thresholds.
    env = make_env(c.env, threads=1)
    big = rollout(env, policy, c.batch * c.split_window, c.horizon, iteration_rng(c.seed + 1, own.iteration, ROLLOUT_STREAM))
    big_scores = policy.step_scores(big.states[:, :-1], big.actions, big.regions)
    thresholds = b.states[r.candidate_steps[:, 0], r.candidate_steps[:, 1], r.axis]

    def big_gradient():
        return estimate_gradient(big_scores, big.rewards, big.alive, c.gamma, c.estimator, c.baseline,
                                 settings.baseline_form)

    def big_single():
        evaluate_thresholds(big, big_gradient(), r.region, p, r.axis, thresholds, settings)

    for fn in (gradient, single, pooled, big_gradient, big_single):
        fn()  # warm-up (imports, caches)
    rows = {"gradient only": [], "single batch": [], "pooled": [], "big gradient": [], "big single": []}
    for _ in range(rounds):
        rows["gradient only"].append(timed(gradient, repeats))
        rows["single batch"].append(timed(single, repeats))
        rows["pooled"].append(timed(pooled, repeats))
        rows["big gradient"].append(timed(big_gradient, repeats))
        rows["big single"].append(timed(big_single, repeats))
    base = statistics.median(rows["gradient only"])
    t_single = statistics.median(rows["single batch"]) - base
    t_pooled = statistics.median(rows["pooled"]) - base
    t_big = statistics.median(rows["big single"]) - statistics.median(rows["big gradient"])
    ratios = [(q - g) / (s - g) for g, s, q in zip(rows["gradient only"], rows["single batch"], rows["pooled"])]
    ratio = t_pooled / t_single
    print(f"\n{name}: search at iteration {own.iteration}, {len(r.thresholds)} candidates, pooled iterations "
          f"{int(r.pool.iterations[0])}..{int(r.pool.iterations[-1])} ({r.pool.trajectories} trajectories, "
          f"ESS {r.pool.ess:.1f})")
    print(f"   gradient estimate (subtracted)   {base * 1e3:7.3f} ms")
    print(f"   single-batch search              {t_single * 1e3:7.3f} ms   (anchor)")
    print(f"   pooled search, K = {c.split_window:<3d}          {t_pooled * 1e3:7.3f} ms   x{ratio:.2f} "
          f"(rounds x{min(ratios):.2f}-x{max(ratios):.2f}); target <= x{TARGET:g}: {'met' if ratio <= TARGET else 'NOT met'}")
    print(f"   for scale: one batch of N = {big.n}     {t_big * 1e3:7.3f} ms   x{t_big / t_single:.2f} "
          f"(the same search on as many trajectories, no weights)")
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
    measure("minigolf preset with retries, N=100, H=200", Config(env="minigolf", expansion_retries=100, **common),
            max(5, args.repeats // 10), args.rounds)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
