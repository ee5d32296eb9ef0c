"""Cost of the experiment layer: parallel speed-up, executor overhead, Ray start-up, report time.

    .venv/bin/python benchmarks/bench_sweep.py [--skip-ray] [--skip-report]

Targets (issue: reproduce Table 1):
1. 8 lqr1d GAPS runs of 1000 iterations with 2 workers: wall time <= 0.6 x the same 8 runs one
   after the other in one process (2 cores), three times; beside it the anchor of the same runs
   in two bare processes with no sweep machinery (what the two cores give);
2. executor overhead per run (local): <= 0.3 s — measured as (wall time of a sweep of 1-iteration
   runs on 1 worker - the time of those trainings alone) / runs;
3. Ray start-up (a local instance, and a two-node simulated cluster), reported apart;
4. gaps report on 60 lqr1d records: <= 10 s.
Records go to a temporary folder, without .rrd views (as `--no-rerun`).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # bind 127.0.0.1

from gaps import train  # noqa: E402
from recorders.mcap_recorder import McapRecorder  # noqa: E402
from replay.report import report  # noqa: E402
from replay.sweep import RecordOptions, plan, sweep  # noqa: E402

NO_RERUN = RecordOptions(rerun=False)


def serial(specs, folder: Path) -> float:
    t0 = time.perf_counter()
    for s in specs:
        rec = McapRecorder(folder / s.path.name, command_line=["bench"])
        train(s.config, rec)
        rec.close()
    return time.perf_counter() - t0


def two_bare_processes(specs, folder: Path) -> float:
    """The same runs split over two plain processes started at once (spawned, as the sweep's
    workers are): the anchor of what two cores give without any sweep machinery."""
    ctx = multiprocessing.get_context("spawn")
    halves = [specs[0::2], specs[1::2]]
    t0 = time.perf_counter()
    procs = [ctx.Process(target=serial, args=(half, folder)) for half in halves]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--skip-report", action="store_true")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 1. parallel speed-up, three times (this machine's second core is noisy), beside the
        # anchor of the same runs in two bare processes (no sweep machinery): what 2 cores give
        ratios, bare = [], []
        for rep in range(3):
            specs = plan(["lqr1d"], ["gaps"], list(range(8)), {"iterations": 1000}, tmp / f"par{rep}")
            (tmp / f"ser{rep}").mkdir()
            t_serial = serial(specs, tmp / f"ser{rep}")
            t0 = time.perf_counter()
            sweep(specs, tmp / f"par{rep}", workers=2, options=NO_RERUN, quiet=True)
            t_par = time.perf_counter() - t0
            (tmp / f"bare{rep}").mkdir()
            t_bare = two_bare_processes(specs, tmp / f"bare{rep}")
            ratios.append(t_par / t_serial)
            bare.append(t_bare / t_serial)
            print(f"  8 lqr1d GAPS runs x 1000 iterations: serial {t_serial:.2f} s, sweep --workers 2 {t_par:.2f} s "
                  f"({t_par / t_serial:.2f}), two bare processes {t_bare:.2f} s ({t_bare / t_serial:.2f})")
        print(f"parallel speed-up: sweep --workers 2 takes {statistics.median(ratios):.2f} of serial, median of 3 "
              f"(target <= 0.60); two bare processes with no sweep machinery: {statistics.median(bare):.2f}")
        # 2. executor overhead per run
        n = 12
        tiny = plan(["lqr1d"], ["gpomdp"], list(range(n)), {"iterations": 1, "eval_episodes": 0}, tmp / "tiny")
        (tmp / "tiny-serial").mkdir()
        t_alone = serial(tiny, tmp / "tiny-serial")
        t0 = time.perf_counter()
        sweep(tiny, tmp / "tiny", workers=1, options=NO_RERUN, quiet=True)
        t_sweep = time.perf_counter() - t0
        over = (t_sweep - t_alone) / n
        print(f"executor overhead, local, {n} one-iteration runs on 1 worker: {over:.3f} s per run (target <= 0.3; "
              f"includes the worker's start-up, {t_sweep:.2f} s in all vs {t_alone:.2f} s of training)")
        # 3. Ray start-up
        if not args.skip_ray:
            import ray  # noqa: PLC0415
            from ray.cluster_utils import Cluster  # noqa: PLC0415

            t0 = time.perf_counter()
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
            t_local = time.perf_counter() - t0
            ray.shutdown()
            t0 = time.perf_counter()
            cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
            cluster.add_node(num_cpus=1)
            ray.init(address=cluster.address, log_to_driver=False)
            t_cluster = time.perf_counter() - t0
            t0 = time.perf_counter()
            sweep(plan(["lqr1d"], ["gpomdp"], [0, 1], {"iterations": 1, "eval_episodes": 0}, tmp / "ray"), tmp / "ray",
                  workers=2, executor="ray", ray_address=cluster.address, options=NO_RERUN, quiet=True)
            t_first = time.perf_counter() - t0
            ray.shutdown()
            cluster.shutdown()
            print(f"Ray start-up: local instance {t_local:.1f} s; two-node simulated cluster {t_cluster:.1f} s; first "
                  f"sweep of 2 one-iteration runs on it (storage check, worker start) {t_first:.1f} s")
        # 4. report on 60 records
        if not args.skip_report:
            many = plan(["lqr1d"], ["gaps", "gpomdp"], list(range(30)), {"iterations": 1000}, tmp / "many")
            sweep(many, tmp / "many", workers=2, options=NO_RERUN, quiet=True)
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                report(tmp / "many", paper=True)
                times.append(time.perf_counter() - t0)
            size = sum(p.stat().st_size for p in (tmp / "many").glob("*.mcap")) / 1e6
            print(f"gaps report on 60 lqr1d records of 1000 iterations ({size:.0f} MB): median {statistics.median(times):.2f} s "
                  f"of 3 (target <= 10 s)")


if __name__ == "__main__":
    main()
