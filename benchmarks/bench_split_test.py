"""Speed of the split tests and of the replay analyses of issue 11, on one core.

    .venv/bin/python benchmarks/bench_split_test.py [--repeats R] [--keep DIR]

Figures (medians of R repeats; measured side by side in this one run, so compare the ratios):
  1. 50-candidate split search (N=100, H=10, lqr1d, one region): the angle test with the exact-zero
     rule (as before issue 11), with the rounding-bound rule (the default), and the inner-product
     test with Holm.                                                   target <= 2 ms, like the angle search
  2. `gaps replay calibrate --draws 200` on 1000-iteration lqr1d records: the preset run (paper
     stop rule, few searches) and a run with retries (many searches); in-process and the whole
     command line (start-up included).                                 target <= 5 s
  3. `truth` on lqr1d: one search, 100000 fresh episodes.              target: seconds, not minutes
Anchors: ../shared/REFERENCE.md (public code ~20 ms per candidate; this toolkit's angle search
~1-2 ms). The machine is shared: the load average is printed with the figures.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as the targets say; must precede the numpy import

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

import replay  # noqa: E402
from bench_core import per_call  # noqa: E402  (benchmarks/ is the script's directory)
from gaps import Config, train  # noqa: E402
from gaps.envs import make_env  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.partition import Partition  # noqa: E402
from gaps.policies import GaussianMean, PiecewisePolicy  # noqa: E402
from gaps.rollout import rollout  # noqa: E402
from gaps.split_search import evaluate_candidates, region_steps, sample_candidates  # noqa: E402
from gaps.split_test import SplitTestSettings  # noqa: E402
from recorders.mcap_recorder import McapRecorder  # noqa: E402
from replay.calibrate import calibrate  # noqa: E402
from replay.truth import search_truth  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def record(path: Path, config: Config) -> Path:
    if not path.exists():
        rec = McapRecorder(path, command_line=["benchmarks/bench_split_test.py"])
        train(config, rec)
        rec.close()
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--keep", metavar="DIR", help="keep the benchmark records in DIR (reused when present)")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} (2-core machine)")

    env, sigma, gamma = make_env("lqr1d"), np.sqrt(0.1), 0.9
    rng = np.random.default_rng(np.random.SeedSequence(0))
    policy = PiecewisePolicy(Partition.whole_space(1), np.zeros((1, 1)), GaussianMean(1, sigma))
    batch = rollout(env, policy, 100, 10, rng)
    scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    steps = sample_candidates(region_steps(batch, 0), gamma, 50, rng)

    def search(settings):
        def fn():  # the gradient estimate is recomputed so that rounding_scale is not cached
            grad = estimate_gradient(scores, batch.rewards, batch.alive, gamma)
            return evaluate_candidates(batch, grad, 0, 1, 0, steps, settings)
        return fn

    def gradient_only():
        return estimate_gradient(scores, batch.rewards, batch.alive, gamma)

    base = per_call(gradient_only, 500, args.repeats)
    rows = [
        ("angles, exact-zero rule (before issue 11)", SplitTestSettings(0.05, 50, 10, zero_rule="exact")),
        ("angles, rounding-bound rule (default)", SplitTestSettings(0.05, 50, 10)),
        ("inner-product, Holm", SplitTestSettings(0.05, 50, 10, test="inner-product", correction="holm")),
    ]
    times = {name: per_call(search(s), 300, args.repeats) - base for name, s in rows}
    anchor = times[rows[0][0]]
    print("\n1. 50-candidate split search, N=100, H=10 (gradient estimate subtracted: "
          f"{base * 1e3:.3f} ms)")
    for name, t in times.items():
        print(f"   {name:45s} {t * 1e3:7.3f} ms   vs target 2 ms: {t / 2e-3:5.2f}x   vs the angle search before: "
              f"{t / anchor:5.2f}x")

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-split-test-"))
    tmp.mkdir(parents=True, exist_ok=True)
    records = {
        "preset (paper stop rule)": record(tmp / "preset.mcap", Config(env="lqr1d", algo="gaps", iterations=1000,
                                                                        seed=0, eval_episodes=100)),
        "Adam 0.01, retries, 15 splits": record(tmp / "retries.mcap", Config(
            env="lqr1d", algo="gaps", iterations=1000, optimizer="adam", step_size=0.01, max_splits=15,
            expansion_retries=1000, seed=0, eval_episodes=100)),
    }
    print("\n2. calibrate --draws 200 on 1000-iteration lqr1d records (target <= 5 s)")
    cli_env = {**os.environ, "PYTHONPATH": str(REPO)}
    for name, path in records.items():
        run = replay.open(path)
        n = len(run.searches)
        for test in ("angles", "inner-product"):
            t_in = statistics.median(_timed(lambda: calibrate(run, draws=200, split_test=test))
                                     for _ in range(max(1, args.repeats // 2)))
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "replay.cli", "replay", "calibrate", str(path), "--draws", "200",
                            "--split-test", test, "--json"], check=True, capture_output=True, env=cli_env)
            t_cli = time.perf_counter() - t0
            print(f"   {name:30s} {n:4d} searches, {test:13s}: in-process {t_in:6.2f} s ({t_in / 5:4.2f}x target), "
                  f"command line {t_cli:6.2f} s ({t_cli / 5:4.2f}x target)")
        run.close()

    print("\n3. truth, lqr1d, one search, 100000 episodes")
    run = replay.open(records["preset (paper stop rule)"])
    t = _timed(lambda: search_truth(run, 0, episodes=100_000))
    print(f"   {t:6.2f} s per search ({len(run.searches[0].result.thresholds)} candidates)")
    run.close()
    print(f"\nload average after: {os.getloadavg()[0]:.2f}; records in {tmp}")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
