"""Speed of the algorithm core on one core, next to the anchors of ../shared/REFERENCE.md.

    .venv/bin/python benchmarks/bench_core.py [--repeats R]

Figures (median of R timed repeats, each averaged over many calls):
  1. GPOMDP iteration on lqr1d, N=1000, H=10: rollout + scores + gradient.   target <= 1 ms
  2. GAPS iteration, N=100, H=10, 8 regions, with a 50-candidate split search. target <= 2 ms
  3. One 1000-candidate split search (N=100, H=10).                           target <= 20 ms
Anchors: the public research implementation, 0.34 s per LQR-1D GAPS iteration (N=100, H=10)
and about 20 ms per split candidate; vectorized numpy GPOMDP, 0.6 ms (N=1000, H=10).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as the targets say; must precede the numpy import

import argparse
import statistics
import time

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

from gaps.envs import make_env
from gaps.gpomdp import estimate_gradient
from gaps.partition import Partition
from gaps.policies import GaussianMean, LinearGaussian, PiecewisePolicy
from gaps.rollout import rollout
from gaps.split_search import evaluate_candidates, region_steps, sample_candidates
from gaps.split_test import SplitTestSettings


def per_call(fn, calls: int, repeats: int) -> float:
    """Median over `repeats` of the mean time of `calls` calls, in seconds."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def eight_region_policy(sigma: float) -> PiecewisePolicy:
    part = Partition.whole_space(1)
    for c in (0.0, -2.0, 2.0, -1.0, 1.0, -3.5, 3.5):
        part = part.split(part.locate(np.array([[c]]))[0], 0, c)
    theta = -0.5 * np.linspace(-4, 4, part.n_regions)[:, None]
    return PiecewisePolicy(part, theta, GaussianMean(1, sigma))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    env, sigma, gamma, horizon = make_env("lqr1d"), np.sqrt(0.1), 0.9, 10
    rng = np.random.default_rng(np.random.SeedSequence(0))

    linear = LinearGaussian(np.array([[-0.5]]), sigma)

    def gpomdp_iteration():
        b = rollout(env, linear, 1000, horizon, rng)
        s = linear.step_scores(b.states[:, :-1], b.actions, b.regions)
        return estimate_gradient(s, b.rewards, b.alive, gamma)

    piecewise = eight_region_policy(sigma)

    def gaps_iteration(candidates=50):
        b = rollout(env, piecewise, 100, horizon, rng)
        s = piecewise.step_scores(b.states[:, :-1], b.actions, b.regions)
        g = estimate_gradient(s, b.rewards, b.alive, gamma)
        steps = sample_candidates(region_steps(b, 0), gamma, candidates, rng)
        return evaluate_candidates(b, g, 0, 1, 0, steps, SplitTestSettings(0.05, candidates, 10))

    batch = rollout(env, piecewise, 100, horizon, rng)
    grad = estimate_gradient(piecewise.step_scores(batch.states[:, :-1], batch.actions, batch.regions), batch.rewards, batch.alive, gamma)
    in_region = region_steps(batch, 0)

    def search_1000():
        steps = sample_candidates(in_region, gamma, 1000, rng)
        return evaluate_candidates(batch, grad, 0, 1, 0, steps, SplitTestSettings(0.05, 1000, 10))

    rows = [
        ("GPOMDP iteration, lqr1d, N=1000, H=10", per_call(gpomdp_iteration, 200, args.repeats), 1e-3, 0.6e-3, "vectorized numpy anchor 0.6 ms"),
        ("GAPS iteration + 50-candidate search, N=100, H=10", per_call(gaps_iteration, 200, args.repeats), 2e-3, 0.34, "public code 0.34 s/iteration"),
        ("1000-candidate split search, N=100, H=10", per_call(search_1000, 20, args.repeats), 20e-3, 1000 * 20e-3, "public code ~20 ms/candidate = 20 s"),
    ]
    print(f"{'benchmark':52s} {'time':>10s} {'target':>8s} {'vs target':>10s} {'speed-up vs anchor':>20s}")
    for name, t, target, anchor, note in rows:
        print(f"{name:52s} {t * 1e3:8.3f} ms {target * 1e3:6.1f} ms {t / target:9.2f}x {anchor / t:12.3g}x  ({note})")


if __name__ == "__main__":
    main()
