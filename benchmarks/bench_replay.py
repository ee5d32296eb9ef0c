"""Speed of replay on lqr1d records, next to the targets of the replay issue.

    .venv/bin/python benchmarks/bench_replay.py

1. `policy_at(iteration=k)` for random k of a 1000-iteration lqr1d GAPS record: target <= 50 ms
   (reported warm — the Run already open — and cold: open the file + one policy_at).
2. `recheck` of every split search of a 300-iteration lqr1d GAPS run: target <= 1 s
   (expansion retries on, so that failed attempts are re-checked too).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

from gaps import Config, train
from recorders.mcap_recorder import McapRecorder
from replay.recheck import recheck
from replay.run import open_run


def record(path: Path, config: Config) -> None:
    rec = McapRecorder(path, command_line=["bench"])
    train(config, rec)
    rec.close()


def main() -> None:
    rng = np.random.default_rng(np.random.SeedSequence(0))
    with tempfile.TemporaryDirectory() as folder:
        long = Path(folder) / "long.mcap"
        record(long, Config(env="lqr1d", algo="gaps", iterations=1000, seed=0))
        ks = rng.integers(0, 1001, size=50)
        cold = []
        for k in ks[:20]:
            t0 = time.perf_counter()
            with open_run(long) as run:
                run.policy_at(iteration=int(k))
            cold.append(time.perf_counter() - t0)
        with open_run(long) as run:
            warm = []
            for k in ks:
                t0 = time.perf_counter()
                run.policy_at(iteration=int(k))
                warm.append(time.perf_counter() - t0)
        size = long.stat().st_size / 1e6

        searched = Path(folder) / "searched.mcap"
        record(searched, Config(env="lqr1d", algo="gaps", iterations=300, optimizer="adam", step_size=0.01,
                                expansion_retries=1000, max_splits=15, seed=0))
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            with open_run(searched) as run:
                report = recheck(run)
            times.append(time.perf_counter() - t0)
        assert report.ok
    print(f"1000-iteration lqr1d record ({size:.1f} MB):")
    print(f"  policy_at, Run open:        median {statistics.median(warm) * 1e3:6.2f} ms, max {max(warm) * 1e3:6.2f} ms"
          f"   target 50 ms: {statistics.median(warm) / 0.05:.3f}x of target")
    print(f"  open + policy_at (cold):    median {statistics.median(cold) * 1e3:6.2f} ms, max {max(cold) * 1e3:6.2f} ms"
          f"   {statistics.median(cold) / 0.05:.3f}x of target")
    print(f"300-iteration lqr1d record, {report.attempts} attempts / {report.searches} searches / "
          f"{report.expansions} expansions:")
    print(f"  open + recheck:             median {statistics.median(times):6.3f} s"
          f"   target 1 s: {statistics.median(times):.3f}x of target")


if __name__ == "__main__":
    main()
