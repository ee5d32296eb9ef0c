"""MuJoCo env-steps per second, N = 100 trajectories, next to the anchors of ../shared/REFERENCE.md.

    .venv/bin/python benchmarks/bench_mujoco.py [--horizon H] [--repeats R] [--threads K] [--tasks ...]

Per task, measured in the same run, interleaved, median of R repeats:
  ours  gaps.rollout.rollout with a piecewise-constant policy of 4 regions in the loop, on
        gaps.mujoco_envs (mujoco.batch.Batch), N = 100 episodes of H steps: simulated
        env-steps (alive steps; Ant episodes may end early) per second;
  (b)   raw mujoco.batch.Batch stepping, closed loop, random actions: ctrl = U[-1, 1], then
        step(nstep=frame_skip) and read qpos, N = 100 simulations, H steps;
  (b')  the same raw loop replaying the clipped actions that `ours` drew, from the same start
        states, stepping the same simulations (Ant: those still running): the same physics, so
        ours/(b') is the overhead of the policy, the rollout arrays and the env wrapper alone. (The cost of a MuJoCo step depends on the state: joint
        limits and contacts that an action sequence activates cost solver time.)
  (a)   gymnasium single env (gymnasium.make("<Task>-v4")), Python loop, random actions,
        reset when an episode ends (fewer episodes than N: the rate does not depend on it).
Targets on 2 cores: ours >= 90% of (b) and >= 2x (a).
Anchors (2 cores, random actions): gymnasium loop 21k / 28k / 5.2k, Batch 2 threads 55k / 84k
/ 11.5k env-steps/s for Swimmer / HalfCheetah / Ant.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # numpy's BLAS stays off the simulation threads

import argparse
import statistics
import time
import warnings

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

from gaps.mujoco_envs import TASKS, MujocoBatchEnv, default_threads
from gaps.partition import Partition
from gaps.policies import GaussianMean, PiecewisePolicy
from gaps.rollout import rollout

N = 100
ANCHORS = {  # REFERENCE.md: (gymnasium single env loop, mujoco.batch 2 threads), env-steps/s
    "swimmer": (21_000, 55_000),
    "halfcheetah": (28_000, 84_000),
    "ant": (5_200, 11_500),
}


def four_region_policy(env, sigma: float = 1 / np.sqrt(3)) -> PiecewisePolicy:
    """A piecewise-constant policy with 4 regions on the first axes of the state.

    Region means near 0 and sigma^2 = 1/3 give actions with the mean and variance of (b)'s
    U[-1, 1], so that both loops simulate comparable motions.
    """
    part = Partition.whole_space(env.state_dim)
    for axis in range(3):
        part = part.split(part.n_regions - 1, axis % env.state_dim, 0.0)
    rng = np.random.default_rng(0)
    theta = rng.uniform(-0.05, 0.05, size=(part.n_regions, env.action_dim))
    return PiecewisePolicy(part, theta, GaussianMean(env.action_dim, sigma))


def ours(env: MujocoBatchEnv, policy, horizon: int, seed: int):
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    batch = rollout(env, policy, N, horizon, rng)
    elapsed = time.perf_counter() - t0
    return float(batch.alive.sum()) / elapsed, batch


def replay(engine, env: MujocoBatchEnv, batch, frame_skip: int) -> float:
    """(b'): raw stepping of the actions `ours` drew (clipped), from the same start states, of the
    same simulations (those still running at each step): env-steps per second."""
    import mujoco  # noqa: PLC0415

    engine.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
    engine.bind("qpos")[:] = env.initial_qpos
    engine.bind("qvel")[:] = env.initial_qvel
    engine.forward()
    ctrl, qpos = engine.bind("ctrl"), engine.bind("qpos")
    actions = np.ascontiguousarray(env.clip(batch.actions).transpose(1, 0, 2))
    ids = [None if alive.all() else np.flatnonzero(alive).astype(np.int32) for alive in batch.alive.T]
    t0 = time.perf_counter()
    for a, running in zip(actions, ids):
        ctrl[:] = a
        engine.step(ids=running, nstep=frame_skip)
        qpos.copy()
    elapsed = time.perf_counter() - t0
    return float(batch.alive.sum()) / elapsed


def raw_batch(engine, frame_skip: int, horizon: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    engine.reset()
    ctrl, qpos = engine.bind("ctrl"), engine.bind("qpos")
    nu = ctrl.shape[1]
    t0 = time.perf_counter()
    for _ in range(horizon):
        ctrl[:] = rng.uniform(-1.0, 1.0, size=(N, nu))
        engine.step(nstep=frame_skip)
        qpos.copy()  # the observation a closed loop reads
    elapsed = time.perf_counter() - t0
    return N * horizon / elapsed


def gymnasium_loop(gym_id: str, horizon: int, episodes: int, seed: int) -> float:
    import gymnasium  # noqa: PLC0415

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make(gym_id)
    env.action_space.seed(seed)
    steps = 0
    t0 = time.perf_counter()
    for e in range(episodes):
        env.reset(seed=seed + e)
        for _ in range(horizon):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            steps += 1
            if terminated or truncated:
                break
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizon", type=int, default=200, help="steps per episode (default: 200)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per method (default: 5)")
    parser.add_argument("--threads", type=int, default=0, help="simulation threads, 0 = all cores (default)")
    parser.add_argument("--gym-episodes", type=int, default=10, help="episodes of the gymnasium loop per repeat")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    from mujoco import batch as mjbatch  # noqa: PLC0415

    threads = args.threads or default_threads()
    print(f"MuJoCo env-steps/s, N={N}, H={args.horizon}, {threads} simulation threads, "
          f"median of {args.repeats} repeats (cores available: {default_threads()})")
    header = (f"{'task':<16}{'ours':>8}{'(b)':>8}{'(b)':>8}{'(a) gym':>9}{'ours/(b)':>10}{'ours/(b)':>10}"
              f"{'ours/(a)':>10}{'(b)/anchor':>12}{'(a)/anchor':>12}")
    print(f"{'':<16}{'':>8}{'random':>8}{'replay':>8}{'':>9}{'random':>10}{'replay':>10}")
    print(header)
    ok = True
    for name in args.tasks:
        task = TASKS[name]
        env = MujocoBatchEnv(name, threads=args.threads)
        policy = four_region_policy(env)
        engine = mjbatch.Batch(env.model, nsim=N, nthread=args.threads)
        ours(env, policy, 20, 0), raw_batch(engine, task.frame_skip, 20, 0)  # warm-up
        a, b, b2, c = [], [], [], []
        for r in range(args.repeats):
            rate, batch = ours(env, policy, args.horizon, r)
            c.append(rate)
            b2.append(replay(engine, env, batch, task.frame_skip))
            b.append(raw_batch(engine, task.frame_skip, args.horizon, r))
            a.append(gymnasium_loop(task.gym_id, args.horizon, args.gym_episodes, 1000 * r))
        a, b, b2, c = (statistics.median(x) for x in (a, b, b2, c))
        anchor_a, anchor_b = ANCHORS[name]
        print(f"{task.gym_id:<16}{c:>8.0f}{b:>8.0f}{b2:>8.0f}{a:>9.0f}{c / b:>10.2f}{c / b2:>10.2f}{c / a:>10.2f}"
              f"{b / anchor_b:>12.2f}{a / anchor_a:>12.2f}")
        ok &= c >= 0.9 * b and c >= 2 * a
    print("targets (ours >= 0.9 x (b) random, ours >= 2 x (a)):", "met" if ok else "NOT met")


if __name__ == "__main__":
    main()
