"""What recording costs (issue 13): the MCAP record of lqr1d against no recording, and its share
of a MuJoCo iteration.

    .venv/bin/python benchmarks/bench_record_cost.py [--repeats 5] [--iterations 1000]
        [--mujoco swimmer] [--mujoco-iterations 3] [--cli] [--profile] [--instructions 200]

Side by side in this one process, runs interleaved round by round (no recording, MCAP with the
writer thread, MCAP written inline), so that the machine's load hits every variant alike:
`gaps.train` on lqr1d GAPS (N=100, H=10) for --iterations iterations, wall and CPU time (CPU of
the whole process: the writer thread included). Ratios are medians over rounds of the per-round
ratio to the run without recording. Targets: MCAP only <= x1.10 of no recording (x1.27 before
the chunk writer), recording <= 3% of a MuJoCo iteration. --cli adds the whole command
(`gaps train --no-rerun` vs `--no-record`, start-up and final evaluation included; child CPU
from wait4). --profile prints where the recording's time goes (cProfile, inline writer);
--instructions N counts instructions per iteration under valgrind, a figure the load cannot
change (minutes).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from gaps import Config, ListRecorder, train
from gaps.events import IterationDone
from recorders import mcap_writer
from recorders.mcap_recorder import McapRecorder

REPO = Path(__file__).resolve().parent.parent


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def timed_train(config: Config, recorder) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    train(config, recorder)
    if recorder is not None:
        recorder.close()
    return time.perf_counter() - t0, time.process_time() - c0


def lqr_ratios(iterations: int, repeats: int, folder: str) -> None:
    config = Config(env="lqr1d", algo="gaps", iterations=iterations, seed=0)
    train(Config(env="lqr1d", algo="gaps", iterations=20, seed=0))  # warm up imports and caches
    variants = {
        "none": lambda i: None,
        "mcap (writer thread)": lambda i: McapRecorder(os.path.join(folder, f"bg{i}.mcap"), command_line=["bench"]),
        "mcap (inline)": lambda i: McapRecorder(os.path.join(folder, f"in{i}.mcap"), command_line=["bench"],
                                                background=False),
    }
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
    for i in range(repeats):
        for name, make in variants.items():
            results[name].append(timed_train(config, make(i)))
    base = results["none"]
    print(f"lqr1d GAPS {iterations} iterations, {repeats} interleaved rounds ({load()}):")
    for name, runs in results.items():
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        line = f"  {name:22s} wall {wall * 1e3 / iterations:6.3f} ms/it  cpu {cpu * 1e3 / iterations:6.3f} ms/it"
        if name != "none":
            rw = sorted(r[0] / b[0] for r, b in zip(runs, base))
            rc = sorted(r[1] / b[1] for r, b in zip(runs, base))
            line += (f"  ratio to none: wall x{statistics.median(rw):.3f}  cpu x{statistics.median(rc):.3f} "
                     f"(rounds: cpu x{rc[0]:.2f}..x{rc[-1]:.2f}; target <= x1.10, was x1.27)")
        print(line)
    events = ListRecorder()
    train(config, events)
    per_it = statistics.median(r[1] for r in base) / iterations
    costs = []
    for i in range(repeats):
        recorder = McapRecorder(os.path.join(folder, f"alone{i}.mcap"), command_line=["bench"])
        c0 = time.process_time()
        for e in events.events:
            recorder.record(e)
        recorder.close()
        costs.append((time.process_time() - c0) / iterations)
    alone = statistics.median(costs)
    print(f"  the recorder alone, fed the run's events: {alone * 1e3:.3f} ms CPU per iteration = "
          f"{alone / per_it:.1%} of a training iteration ({per_it * 1e3:.3f} ms CPU)")


class ThreadClock:
    """CPU seconds the writer thread spends on its jobs (wraps ChunkWriter._run)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._real = mcap_writer.ChunkWriter._run

    def __enter__(self):
        clock = self

        def run(writer, job, args):
            c0 = time.thread_time()
            try:
                clock._real(writer, job, args)
            finally:
                clock.seconds += time.thread_time() - c0

        mcap_writer.ChunkWriter._run = run
        return self

    def __exit__(self, *exc) -> None:
        mcap_writer.ChunkWriter._run = self._real


class Timed:
    """A recorder wrapper that adds up the caller's CPU time inside record() and close()."""

    def __init__(self, inner) -> None:
        self.inner, self.seconds, self.iterations = inner, 0.0, 0

    def record(self, event) -> None:
        c0 = time.thread_time()
        self.inner.record(event)
        self.seconds += time.thread_time() - c0
        self.iterations += isinstance(event, IterationDone)

    def close(self) -> None:
        c0 = time.thread_time()
        self.inner.close()
        self.seconds += time.thread_time() - c0


def mujoco_share(env: str, iterations: int, folder: str) -> None:
    config = Config(env=env, algo="gaps", iterations=iterations, seed=0)
    train(Config(env=env, algo="gaps", iterations=1, seed=0))  # warm up the simulator
    t0 = time.perf_counter()
    train(config)
    bare = (time.perf_counter() - t0) / iterations
    with ThreadClock() as thread:
        timed = Timed(McapRecorder(os.path.join(folder, f"{env}.mcap"), command_line=["bench"]))
        t0 = time.perf_counter()
        train(config, timed)
        timed.close()
        recorded = (time.perf_counter() - t0) / iterations
    size = os.path.getsize(os.path.join(folder, f"{env}.mcap")) / iterations
    caller, writer = timed.seconds / iterations, thread.seconds / iterations
    print(f"{env} GAPS iteration ({iterations} iterations, {load()}): {bare:.3f} s without recording, "
          f"{recorded:.3f} s with; {size / 1e6:.2f} MB per iteration")
    print(f"  recording CPU per iteration: {caller * 1e3:.1f} ms in the training thread (encoding) + "
          f"{writer * 1e3:.1f} ms on the writer thread (CRC, zstd, write) = {(caller + writer) / bare:.2%} of an "
          f"iteration (target <= 3%)")


def cli_ratio(iterations: int, repeats: int, folder: str) -> None:
    def run(*flags: str) -> tuple[float, float]:
        t0 = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-m", "replay.cli", "train", "--env", "lqr1d", "--iterations",
                                  str(iterations), "--quiet", *flags], stdout=subprocess.DEVNULL, cwd=folder,
                                 env={**os.environ, "PYTHONPATH": str(REPO)})
        _, status, usage = os.wait4(child.pid, 0)
        assert status == 0, status
        return time.perf_counter() - t0, usage.ru_utime + usage.ru_stime

    rows = {"--no-record": [], "--no-rerun": []}
    for i in range(repeats):
        rows["--no-record"].append(run("--no-record"))
        rows["--no-rerun"].append(run("--no-rerun", "--out", f"cli{i}"))
    base = rows["--no-record"]
    print(f"whole command, gaps train --env lqr1d --iterations {iterations} ({load()}):")
    for flag, runs in rows.items():
        line = (f"  {flag:12s} wall {statistics.median(r[0] for r in runs):.2f} s  "
                f"cpu {statistics.median(r[1] for r in runs):.2f} s")
        if flag != "--no-record":
            line += (f"  ratio: wall x{statistics.median(r[0] / b[0] for r, b in zip(runs, base)):.3f}  "
                     f"cpu x{statistics.median(r[1] / b[1] for r, b in zip(runs, base)):.3f}")
        print(line)


INSTRUCTIONS_SCRIPT = """
import os, sys, tempfile
from gaps import Config, train
from recorders.mcap_recorder import McapRecorder
n, kind = int(sys.argv[1]), sys.argv[2]
rec = McapRecorder(os.path.join(tempfile.mkdtemp(), "v.mcap"), command_line=["bench"]) if kind == "mcap" else None
train(Config(env="lqr1d", algo="gaps", iterations=n, seed=0), rec)
if rec is not None:
    rec.close()
"""


def instructions(iterations: int) -> None:
    """Instructions per iteration under valgrind (callgrind): a figure the machine's load cannot change."""
    if shutil.which("valgrind") is None:
        print("instructions: valgrind is not installed; skipped")
        return
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1"}  # no BLAS threads spinning

    def count(n: int, kind: str) -> int:
        done = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, "-c",
                               INSTRUCTIONS_SCRIPT, str(n), kind], capture_output=True, text=True, env=env, check=True)
        return int(done.stderr.split("Collected :")[1].split()[0])

    per = {kind: (count(iterations + 1, kind) - count(1, kind)) / iterations for kind in ("none", "mcap")}
    print(f"instructions per lqr1d iteration ((n+1 it - 1 it)/n, n={iterations}, callgrind): "
          f"{per['none'] / 1e6:.2f} M training, {per['mcap'] / 1e6:.2f} M with the MCAP record: "
          f"x{per['mcap'] / per['none']:.3f}")


def profile(iterations: int, folder: str) -> None:
    config = Config(env="lqr1d", algo="gaps", iterations=iterations, seed=0)
    recorder = Timed(McapRecorder(os.path.join(folder, "profile.mcap"), command_line=["bench"], background=False))
    profiler = cProfile.Profile()
    profiler.enable()
    train(config, recorder)
    recorder.close()
    profiler.disable()
    print(f"where the time goes (cProfile, inline writer, {iterations} iterations; recording = everything under "
          "McapRecorder.record and close):")
    stats = pstats.Stats(profiler)
    stats.sort_stats("cumulative").print_stats(r"mcap_recorder|mcap_writer|codec|schema\.py|zstd|crc32|posix.write|train\.py", 18)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--mujoco", default="swimmer", help="MuJoCo task for the share line ('' to skip)")
    parser.add_argument("--mujoco-iterations", type=int, default=3)
    parser.add_argument("--cli", action="store_true", help="also measure the whole command line")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--instructions", type=int, default=0, metavar="N",
                        help="also count instructions per iteration over N iterations under valgrind (minutes)")
    args = parser.parse_args()
    print(f"threads: {threading.active_count()}, cores: {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as folder:
        lqr_ratios(args.iterations, args.repeats, folder)
        if args.mujoco:
            mujoco_share(args.mujoco, args.mujoco_iterations, folder)
        if args.cli:
            cli_ratio(args.iterations, args.repeats, folder)
        if args.profile:
            profile(args.iterations, folder)
        if args.instructions:
            instructions(args.instructions)


if __name__ == "__main__":
    main()
