"""The cost of a run (issue 13): every line of the issue's table, measured side by side in one run.

    .venv/bin/python benchmarks/bench_cost.py [--repeats R] [--mujoco-repeats R] [--quick]

Ratios of ours to ours are measured live, interleaved, medians of R runs; the one outside figure
is the anchor of ../shared/REFERENCE.md: the public research code's GAPS on LQR 1-D (N=100,
H=10) costs 0.224 s per iteration ((25 it - 5 it)/20, whole-process CPU, measured on this kind
of machine). The machine's load (uptime) is printed first and last: on 2 shared cores every
figure moves with it, ratios measured side by side much less.

Lines (targets from the issue):
 1. GAPS LQR-1D iteration, N=100, H=10, no recording: (1000 it - 1 it)/999 of whole-process CPU
    (user + system, every thread) of `gaps train --env lqr1d --no-record`. Target <= 0.7 ms,
    i.e. >= 300x the research code.
 2. Start-up: `gaps train --env lqr1d --iterations 1 --no-record --no-rerun`, whole-process
    CPU. Target <= 0.4 s. The slowest imports on that path follow (python -X importtime).
 3. lqr1d GAPS 1000 iterations, MCAP only (--no-rerun) vs no recording, whole-process CPU:
    target <= x1.10.
 4. The default (MCAP + Rerun) vs no recording, likewise: target <= x1.20.
 5. MuJoCo GAPS rollout (gaps.rollout, a 4-region piecewise-constant policy, N=100, the
    preset's H but 100 for Ant, 2 threads) vs raw mujoco.batch stepping of the same (clipped)
    actions from the same start states, stepping the same simulations (those still running:
    set ctrl, step, read qpos). Target >= 0.95 for each task. Both loops run the same physics,
    whose duration under load varies between runs more than the loops differ; so the figure
    adds the time each loop spends between engine calls, measured in its own run, to the same
    physics time (see `mujoco_rollout_line`); the ratio of whole runs is beside it.
 6. Recording (MCAP + Rerun, as `gaps train` records) as a share of a MuJoCo GAPS iteration
    (N=100, preset H, 2 threads; 2 iterations, Ant 1, after a first one): time inside the recorders' record() per iteration over the
    iteration's wall time (the target: <= 3%); beside it the iteration's wall time and its
    whole-process CPU (where a recorder's background threads count) with recording over without,
    the same run alternately.
 7. Ant GAPS iteration (N=100, H=200, 2 threads, MCAP + Rerun recording, an expansion attempt
    in every iteration): wall time per iteration and where it goes, from cProfile: physics
    (mujoco.batch), the env wrapper around it, the policy (actions, scores), the gradient, the
    split search, recording, the rest.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

RESEARCH_CODE_SECONDS_PER_ITERATION = 0.224  # REFERENCE.md, LQR 1-D GAPS, N=100, H=10
REPO = Path(__file__).resolve().parent.parent
MUJOCO_TASKS = ("swimmer", "halfcheetah", "ant")


def load() -> str:
    return os.popen("uptime").read().strip().split("load average:")[-1].strip()


def cli_cpu(*args: str) -> float:
    """Whole-process CPU seconds (user + system, all threads) of one `gaps` command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "replay.cli", *args], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def line(label: str, figure: str, versus: str, target: str, met: bool) -> None:
    print(f"{label:64s} {figure:>12s}  {versus:34s} target {target:10s} {'met' if met else 'NOT met'}")


# -- lines 1-4: the command line, whole-process CPU ------------------------------------------------
def lqr_lines(repeats: int, folder: str) -> None:
    lqr = ["train", "--env", "lqr1d", "--algo", "gaps", "--seed", "0", "--quiet"]
    runs = {"1 it": [], "none": [], "mcap": [], "default": []}
    for r in range(repeats):  # interleaved, so that a change of load hits every variant alike
        out = os.path.join(folder, f"lqr-{r}")
        runs["1 it"].append(cli_cpu(*lqr, "--iterations", "1", "--no-record", "--no-rerun"))
        runs["none"].append(cli_cpu(*lqr, "--iterations", "1000", "--no-record"))
        runs["mcap"].append(cli_cpu(*lqr, "--iterations", "1000", "--no-rerun", "--force", "--out", out + "-m"))
        runs["default"].append(cli_cpu(*lqr, "--iterations", "1000", "--force", "--out", out + "-d"))
    per_runs = [(n - one) / 999 for n, one in zip(runs["none"], runs["1 it"])]
    per_it = statistics.median(per_runs)
    start = statistics.median(runs["1 it"])
    none = statistics.median(runs["none"])
    mcap = statistics.median(m / n for m, n in zip(runs["mcap"], runs["none"]))
    default = statistics.median(d / n for d, n in zip(runs["default"], runs["none"]))
    speedup = RESEARCH_CODE_SECONDS_PER_ITERATION / per_it
    line("1. GAPS LQR-1D iteration, N=100 H=10, no recording", f"{per_it * 1e3:.3f} ms",
         f"{speedup:.0f}x the research code (fastest run {min(per_runs) * 1e3:.3f})", "<= 0.7 ms", per_it <= 0.7e-3)
    line("2. gaps train --env lqr1d --iterations 1 --no-record --no-rerun", f"{start:.3f} s CPU",
         "", "<= 0.4 s", start <= 0.4)
    line("3. lqr1d 1000 iterations, MCAP only vs no recording", f"x{mcap:.3f}",
         f"(none: {none:.2f} s CPU)", "<= x1.10", mcap <= 1.10)
    line("4. lqr1d 1000 iterations, MCAP + Rerun vs no recording", f"x{default:.3f}", "", "<= x1.20", default <= 1.20)


def slowest_imports(count: int = 6) -> str:
    """The heaviest top-level imports of the start-up path, by python -X importtime."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "replay.cli", "train", "--env", "lqr1d", "--iterations", "1",
         "--no-record", "--no-rerun", "--quiet"], cwd=REPO, capture_output=True, text=True, check=True)
    by_package: dict[str, int] = {}
    for row in proc.stderr.splitlines():
        if not row.startswith("import time:") or "self [us]" in row:
            continue
        self_us, _, name = (part.strip() for part in row[len("import time:"):].split("|"))
        root = name.split(".")[0]
        by_package[root] = by_package.get(root, 0) + int(self_us)
    top = sorted(by_package.items(), key=lambda kv: -kv[1])[:count]
    return ", ".join(f"{name} {us / 1e3:.0f} ms" for name, us in top)


# -- line 5: MuJoCo rollout vs raw stepping ---------------------------------------------------------
class PhysicsClock:
    """Stands in for a mujoco.batch.Batch's engine object: adds up the wall time of its step calls."""

    def __init__(self, engine) -> None:
        self.engine, self.seconds = engine, 0.0

    def step(self, *args):
        t = time.perf_counter()
        try:
            return self.engine.step(*args)
        finally:
            self.seconds += time.perf_counter() - t

    def __getattr__(self, name):
        return getattr(self.engine, name)


def mujoco_rollout_line(task: str, horizon: int, repeats: int) -> tuple[float, float, float]:
    """(ours vs raw from the time between engine calls, ours vs raw by whole runs, ours in env-steps/s).

    Both loops run the same physics; under load its duration varies between runs by more than
    the few percent the loops differ by. So the first figure times, in each loop's own run, what
    it does between engine calls (the rollout's policy, env wrapper and arrays; the raw loop's
    ctrl write and qpos read) and adds each to the same physics time, the rollout's:
    (physics + raw's time between calls) / (physics + ours). The second divides whole runs,
    each raw replay between two identical rollouts (same seed: same physics).
    """
    from bench_mujoco import N, four_region_policy, replay  # noqa: PLC0415 - loads MuJoCo
    from mujoco import batch as mjbatch  # noqa: PLC0415

    from gaps.mujoco_envs import MujocoBatchEnv  # noqa: PLC0415
    from gaps.rollout import rollout  # noqa: PLC0415

    env = MujocoBatchEnv(task, threads=2)
    policy = four_region_policy(env)
    engine = mjbatch.Batch(env.model, nsim=N, nthread=2)
    rollout(env, policy, N, 20, np.random.default_rng(0))  # warm-up: threads, caches
    ours_clock, raw_clock = PhysicsClock(env.engine._b), PhysicsClock(engine._b)  # noqa: SLF001 - measuring only
    env.engine._b, engine._b = ours_clock, raw_clock  # noqa: SLF001
    between, whole, rates = [], [], []
    for r in range(repeats):
        times, physics = [], []
        for _ in range(2):  # the same rollout twice (same seed: same physics), around the replay
            ours_clock.seconds = 0.0
            t = time.perf_counter()
            batch = rollout(env, policy, N, horizon, np.random.default_rng(r))
            times.append(time.perf_counter() - t)
            physics.append(ours_clock.seconds)
            if len(times) == 1:
                raw_clock.seconds = 0.0
                steps = int(batch.alive.sum())
                raw_time = steps / replay(engine, env, batch, env.task.frame_skip)
                raw_between = raw_time - raw_clock.seconds
        for t, phys in zip(times, physics):
            between.append((phys + raw_between) / t)
        whole.append(raw_time / statistics.mean(times))
        rates.append(steps / statistics.mean(times))
    return statistics.median(between), statistics.median(whole), statistics.median(rates)


# -- lines 6 and 7: MuJoCo iterations with recording ------------------------------------------------
class Clocked:
    """Wraps a recorder: time inside record(), and wall / process-CPU clock at each IterationDone."""

    def __init__(self, inner) -> None:
        self.inner, self.inside, self.marks, self.by_kind = inner, [0.0], [], {}

    def record(self, event) -> None:
        from gaps.events import IterationDone  # noqa: PLC0415

        t = time.perf_counter()
        self.inner.record(event)
        spent = time.perf_counter() - t
        self.inside[-1] += spent
        kind = type(event).__name__
        self.by_kind[kind] = self.by_kind.get(kind, 0.0) + spent
        if isinstance(event, IterationDone):
            self.marks.append((time.perf_counter(), time.process_time()))
            self.inside.append(0.0)

    def close(self) -> None:
        self.inner.close()


def recorders(folder: str, name: str):
    from gaps.events import Tee  # noqa: PLC0415
    from recorders.mcap_recorder import McapRecorder  # noqa: PLC0415
    from recorders.rerun_recorder import RerunRecorder  # noqa: PLC0415

    path = Path(folder) / f"{name}.mcap"
    return Tee(McapRecorder(path, force=True, command_line=["bench_cost"]),
               RerunRecorder(path.with_suffix(".rrd"), force=True, command_line=["bench_cost"]))


def per_iteration(clocked: Clocked) -> tuple[list[float], list[float], list[float]]:
    """Wall, CPU and time inside the recorder of each iteration after the first."""
    wall = [b[0] - a[0] for a, b in zip(clocked.marks, clocked.marks[1:])]
    cpu = [b[1] - a[1] for a, b in zip(clocked.marks, clocked.marks[1:])]
    return wall, cpu, clocked.inside[1:len(clocked.marks)]


def recording_share_line(task: str, iterations: int, repeats: int, folder: str) -> tuple[float, float, float]:
    """(time inside record() / iteration wall, iteration wall with / without, CPU with / without)."""
    from gaps import Config, NullRecorder, train  # noqa: PLC0415

    config = Config(env=task, algo="gaps", iterations=iterations + 1, eval_episodes=0, threads=2, seed=0)
    shares, wall_ratios, cpu_ratios = [], [], []
    for r in range(repeats):  # the same run (same seed) without and with recording, alternately
        bare = Clocked(NullRecorder())
        train(config, bare)
        rec = Clocked(recorders(folder, f"{task}-{r}"))
        train(config, rec)
        rec.close()
        wall, cpu, inside = per_iteration(rec)
        wall_bare, cpu_bare, _ = per_iteration(bare)
        shares.append(sum(inside) / sum(wall))
        wall_ratios.append(sum(wall) / sum(wall_bare))
        cpu_ratios.append(sum(cpu) / sum(cpu_bare))
    return statistics.median(shares), statistics.median(wall_ratios), statistics.median(cpu_ratios)


def ant_profile(iterations: int, folder: str) -> None:
    from gaps import Config, train  # noqa: PLC0415

    config = Config(env="ant", algo="gaps", iterations=iterations, eval_episodes=0, threads=2, seed=0,
                    max_epoch_iterations=1, expansion_retries=iterations)
    rec = Clocked(recorders(folder, "ant-profile"))
    profile = cProfile.Profile()
    t = time.perf_counter()
    profile.enable()
    train(config, rec)
    profile.disable()
    total = time.perf_counter() - t
    rec.close()
    stats = pstats.Stats(profile).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}

    def cumulative(file_end: str, name: str) -> float:
        return sum(v[3] for (f, _, n), v in stats.items() if f.endswith(file_end) and n == name)

    physics = sum(v[2] for (f, _, n), v in stats.items() if n.startswith("<built-in method mujoco._batch."))
    env_step = cumulative("mujoco_envs.py", "step") + cumulative("mujoco_envs.py", "reset")
    parts = {
        "physics (mujoco.batch step/forward/reset)": physics,
        "env wrapper (clip, rewards, observations)": env_step - physics,
        "policy: actions in the rollout (locate + sample)": cumulative("policies.py", "act"),
        "rollout bookkeeping (arrays)": cumulative("rollout.py", "rollout") - env_step - cumulative("policies.py", "act"),
        "policy: score vectors": cumulative("policies.py", "step_scores"),
        "gradient (GPOMDP + baseline)": cumulative("gpomdp.py", "estimate_gradient"),
        "convergence test": cumulative("convergence.py", "update"),
        "split search (expand)": cumulative("train.py", "expand") - rec.by_kind.get("SplitSearched", 0.0),
        "recording (MCAP + Rerun record())": sum(rec.inside),
    }
    per = total / iterations
    print(f"7. Ant GAPS iteration, N=100 H=200, 2 threads, MCAP + Rerun, an expansion attempt every iteration: "
          f"{per:.2f} s wall per iteration ({iterations} iterations, under cProfile)")
    for name, seconds in parts.items():
        print(f"     {name:52s} {seconds / iterations * 1e3:9.1f} ms  {seconds / total:6.1%}")
    rest = total - sum(parts.values())
    print(f"     {'the rest (loop, events, optimizer, env and recorder set-up)':52s} "
          f"{rest / iterations * 1e3:9.1f} ms  {rest / total:6.1%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="runs of each command line (lines 1-4)")
    parser.add_argument("--mujoco-repeats", type=int, default=3, help="repeats of the MuJoCo lines (5, 6)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats and iterations (a smoke run)")
    parser.add_argument("--lines", default="1234567", help="which lines to measure, e.g. 5 or 567 (default: all)")
    args = parser.parse_args()
    repeats, mj_repeats = (2, 1) if args.quick else (args.repeats, args.mujoco_repeats)
    print(f"load at start: {load()}   ({os.cpu_count()} cores; python {sys.version.split()[0]})")
    with tempfile.TemporaryDirectory() as folder:
        if set(args.lines) & set("1234"):
            lqr_lines(repeats, folder)
            print(f"   slowest imports on the start-up path: {slowest_imports()}")
        from gaps.envs import env_preset  # noqa: PLC0415

        for task in MUJOCO_TASKS if "5" in args.lines else ():
            # Ant at H=100: a ratio per step needs no 200 steps of the slowest task
            horizon = 100 if task == "ant" else env_preset(task).horizon
            ratio, whole, rate = mujoco_rollout_line(task, horizon, mj_repeats)
            line(f"5. {task}: GAPS rollout vs raw mujoco.batch, same actions", f"{ratio:.3f}",
                 f"(whole runs {whole:.3f}; {rate:.0f}/s)", ">= 0.95", ratio >= 0.95)
        for task in MUJOCO_TASKS if "6" in args.lines else ():
            share, wall_ratio, cpu_ratio = recording_share_line(
                task, 1 if args.quick or task == "ant" else 2, min(mj_repeats, 2) if task == "ant" else mj_repeats, folder)
            line(f"6. {task}: recording share of a GAPS iteration", f"{share:.2%}",
                 f"(wall x{wall_ratio:.3f}, CPU x{cpu_ratio:.3f})", "<= 3%", share <= 0.03)
        if "7" in args.lines:
            ant_profile(2, folder)
    print(f"load at end: {load()}")


if __name__ == "__main__":
    main()
