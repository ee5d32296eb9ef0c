"""Final J of GPOMDP and GAPS on lqr1d / lqr2d next to the exact best linear policy.

    .venv/bin/python benchmarks/results_lqr.py [--seeds 5] [--episodes 50000]

GPOMDP's final K is scored exactly (closed form); GAPS's piecewise policy by Monte Carlo
(fresh seeded episodes, 95% CI). Two GAPS configurations: the paper's presets (appendix C,
constant step 0.001, expansion stops at the first failed attempt), and the configuration of
tests/test_train.py (Adam 0.01, failed attempts retried, at most 15 splits, 2000 iterations).
"""

from __future__ import annotations

import argparse

import numpy as np

from gaps import Config, train
from gaps.envs import make_env
from gaps.evaluate import evaluate
from gaps.lqr_exact import best_linear_policy, expected_return

CONFIGS = {
    "gpomdp (preset)": dict(algo="gpomdp"),
    "gaps (paper preset)": dict(algo="gaps"),
    "gaps (adam, retries, <=16 regions)": dict(
        algo="gaps", iterations=2000, optimizer="adam", step_size=0.01, expansion_retries=1000, max_splits=15
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=50_000)
    args = parser.parse_args()
    for env_name in ("lqr1d", "lqr2d"):
        env = make_env(env_name)
        base = Config(env=env_name).resolved()
        _, best = best_linear_policy(env, base.sigma, base.horizon, base.gamma)
        print(f"\n{env_name}: best linear policy J* = {best:.4f}  (sigma^2 = {base.sigma**2:.3g}, H = {base.horizon}, gamma = {base.gamma})")
        print(f"  {'configuration':38s} {'seed':>4s} {'J':>9s} {'95% CI':>20s} {'gap to J*':>9s} {'params':>6s}  expansions")
        for name, settings in CONFIGS.items():
            gaps_ = []
            for seed in range(args.seeds):
                r = train(Config(env=env_name, seed=seed, **settings))
                c = r.config
                if c.algo == "gpomdp":
                    J, ci = expected_return(env, r.policy.K, c.sigma, c.horizon, c.gamma), "exact"
                else:
                    ev = evaluate(env, r.policy, args.episodes, c.horizon, c.gamma, seed=10_000 + seed)
                    J, ci = ev.J, f"[{ev.ci95[0]:.3f}, {ev.ci95[1]:.3f}]"
                gap = (best - J) / abs(best)
                gaps_.append(gap)
                stop = f" ({r.expansion_stopped})" if r.expansion_stopped else ""
                print(f"  {name:38s} {seed:4d} {J:9.4f} {ci:>20s} {100 * gap:8.2f}% {r.policy.n_params:6d}  {r.n_splits}{stop}")
            print(f"  {'':38s} mean gap to J*: {100 * np.mean(gaps_):.2f}%")


if __name__ == "__main__":
    main()
