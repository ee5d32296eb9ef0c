"""The cost of pinning numpy's and OpenBLAS's CPU paths (gaps.cpu_dispatch), per iteration.

    .venv/bin/python benchmarks/bench_cpu_pin.py [--repeats R] [--quick]

Every `gaps` process pins them by default; `GAPS_CPU_DISPATCH=native` leaves numpy's SIMD
dispatch and OpenBLAS's kernel choice to the CPU (what the toolkit did before). For each task,
`gaps train --no-record --no-rerun` runs with both settings alternately, R times; the figure is
the per-iteration whole-process CPU time, (n iterations - 1 iteration) / (n - 1), median over
the runs, and its ratio pinned / native (target: <= 1.05, issue 18). The machine's load is
printed first and last: on shared cores the absolute figures move with it, the ratio much less.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGET = 1.05
# (label, train flags, iterations): one-thread MuJoCo, so that only the pin differs
TASKS = (
    ("lqr1d GAPS, N=100 H=10", ["--env", "lqr1d", "--algo", "gaps"], 1000),
    ("lqr2d GAPS, N=100 H=10", ["--env", "lqr2d", "--algo", "gaps"], 500),
    ("minigolf GAPS, N=100 H=200", ["--env", "minigolf", "--algo", "gaps"], 100),
    ("swimmer GAPS, N=100 H=200, 1 thread", ["--env", "swimmer", "--algo", "gaps", "--threads", "1"], 4),
    ("halfcheetah GPOMDP, N=100 H=100, 1 thread", ["--env", "halfcheetah", "--algo", "gpomdp", "--threads", "1"], 4),
)


def load() -> str:
    return os.popen("uptime").read().strip().split("load average:")[-1].strip()


def cpu_seconds(flags: list[str], iterations: int, native: bool) -> float:
    """Whole-process CPU seconds (user + system, all threads) of one `gaps train`."""
    env = {k: v for k, v in os.environ.items() if k not in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE",
                                                             "OPENBLAS_NUM_THREADS", "GAPS_CPU_DISPATCH")}
    if native:
        env["GAPS_CPU_DISPATCH"] = "native"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "replay.cli", "train", *flags, "--seed", "0", "--iterations", str(iterations),
                    "--quiet", "--no-record", "--no-rerun"], check=True, cwd=REPO, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def per_iteration(flags: list[str], iterations: int, repeats: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"pinned": [], "native": []}
    for r in range(repeats):
        order = ("pinned", "native") if r % 2 == 0 else ("native", "pinned")  # alternated
        for mode in order:
            one = cpu_seconds(flags, 1, mode == "native")
            many = cpu_seconds(flags, iterations, mode == "native")
            out[mode].append((many - one) / (iterations - 1))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="alternated runs of each mode per task (default: 5)")
    parser.add_argument("--quick", action="store_true", help="LQR only, 3 repeats (a smoke run)")
    args = parser.parse_args()
    tasks = TASKS[:2] if args.quick else TASKS
    repeats = 3 if args.quick else args.repeats
    print(f"load before: {load()}")
    for label, flags, iterations in tasks:
        runs = per_iteration(flags, iterations, repeats)
        pinned, native = statistics.median(runs["pinned"]), statistics.median(runs["native"])
        ratios = [p / n for p, n in zip(runs["pinned"], runs["native"])]
        ratio = statistics.median(ratios)
        print(f"{label:44s} pinned {pinned * 1e3:9.3f} ms  native {native * 1e3:9.3f} ms  pinned/native x{ratio:.3f} "
              f"(runs {min(ratios):.2f}-{max(ratios):.2f})  target <= x{TARGET:.2f} {'met' if ratio <= TARGET else 'NOT met'}")
    print(f"load after: {load()}")


if __name__ == "__main__":
    main()
