"""GAPS (Algorithms 1-2) and the GPOMDP baseline, top to bottom.

One loop serves both algorithms; GPOMDP is the same loop with a linear policy and no
expansions. Each iteration:

1. roll out N trajectories with the current policy (randomness from
   SeedSequence(seed, spawn_key=(k, 0)), so any iteration's batch can be drawn again alone);
2. estimate the gradient (per step, per trajectory, mean) with GPOMDP and its baseline;
3. GAPS only: if the epoch has converged (`gaps.convergence`), try to expand: regions in
   descending order of gradient variance, for each region the axes in the configured order,
   for each (region, axis) a split search over sampled candidates (`gaps.split_search`),
   on this iteration's batch or, with `split_window` K > 1, on the last K batches of the
   convergence window, importance-weighted (`gaps.pooling`);
   the first search with a valid candidate splits its region. Parameters are replicated, the
   optimizer state grows, and this iteration's update uses the post-split gradient computed
   from the same samples (Lemma 3.1), which is the one step of Algorithm 2, line 13.
   If no region yields a valid split, expansion stops for the rest of the run (Algorithm 1,
   line 10), and the run goes on optimizing the final space; `expansion_retries` > 0
   tolerates that many failed attempts, each retried after a fresh convergence window;
4. one optimizer step; events go to the recorder.

After the last iteration the final policy is evaluated on fresh episodes of its own seed
stream (`RunEvaluated`). The loop's whole state is one `TrainState`, so a run can be
continued exactly from a state rebuilt from its record (`replay.resume`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .convergence import ConvergenceTest
from .envs import make_env
from .evaluate import evaluate
from .events import (
    IterationDone,
    NullRecorder,
    Recorder,
    RunEvaluated,
    RunFinished,
    RunStarted,
    SplitApplied,
    SplitSearched,
    SplitTestSettings,
)
from .gpomdp import estimate_gradient
from .optim import Adam, ConstantStep, make_optimizer, scheduled_step
from .partition import Partition
from .policies import GaussianMean, LinearGaussian, PiecewisePolicy, Softmax
from .pooling import WindowBatch, pool_window
from .rollout import rollout
from .split_search import evaluate_candidates, region_steps, region_variances, sample_candidates

ROLLOUT_STREAM, SEARCH_STREAM, EVALUATION_STREAM = 0, 1, 2


class TrainingDiverged(RuntimeError):
    """A non-finite return or gradient; the message names the iteration."""


@dataclass(frozen=True)
class TrainResult:
    config: Config
    policy: LinearGaussian | PiecewisePolicy
    J: np.ndarray  # (iterations,) batch mean return per iteration
    n_splits: int
    split_iterations: list[int]
    reason: str
    expansion_stopped: str
    evaluation: RunEvaluated | None = None  # the final policy on fresh episodes (None: not evaluated)


@dataclass
class TrainState:
    """Everything the loop carries from one iteration to the next.

    At the start of iteration `iteration` this is the whole state of a run: `train(config,
    recorder, start=state)` continues exactly where the run that produced it stood
    (`replay.resume` rebuilds it from a record).
    """

    iteration: int  # the next iteration to run
    policy: LinearGaussian | PiecewisePolicy
    optimizer: ConstantStep | Adam
    convergence: ConvergenceTest
    epoch: int = 0
    since: int = 0  # first iteration of the current convergence window
    failures: int = 0  # expansion attempts that found no valid split
    expanding: bool = False
    expansion_stopped: str = ""  # "", "no valid split" or "max splits"
    split_iterations: list[int] = field(default_factory=list)
    returns_history: list[float] = field(default_factory=list)  # batch mean J of every completed iteration
    # split_window > 1: the last K - 1 batches of the convergence window (iterations >= since),
    # oldest first, that the next pooled search will use beside its own
    window: deque[WindowBatch] = field(default_factory=deque)


def iteration_rng(seed: int, iteration: int, stream: int) -> np.random.Generator:
    """The generator of one iteration's rollouts (stream 0) or split searches (stream 1)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(iteration, stream))))


def evaluation_key(iterations: int) -> tuple[int, int]:
    """Spawn key of the final evaluation after `iterations` completed iterations."""
    return (iterations, EVALUATION_STREAM)


def initial_policy(config: Config, env) -> LinearGaussian | PiecewisePolicy:
    """theta = 0: K = 0 for GPOMDP, one region with mean 0 (or logit 0) for GAPS."""
    if config.algo == "gpomdp":
        return LinearGaussian(np.zeros((env.action_dim, env.state_dim)), config.sigma)
    base = Softmax(env.discrete_actions) if env.discrete_actions else GaussianMean(env.action_dim, config.sigma)
    return PiecewisePolicy(Partition.whole_space(env.state_dim), np.zeros((1, base.n_params)), base)


def new_optimizer(config: Config, n_params: int) -> ConstantStep | Adam:
    c = config
    return make_optimizer(c.optimizer, c.step_size, n_params, c.adam_beta1, c.adam_beta2, c.adam_eps)


def new_convergence_test(config: Config) -> ConvergenceTest:
    return ConvergenceTest(config.convergence_window, config.convergence_threshold)


def initial_state(config: Config, env) -> TrainState:
    policy = initial_policy(config, env)
    return TrainState(
        iteration=0,
        policy=policy,
        optimizer=new_optimizer(config, policy.n_params),
        convergence=new_convergence_test(config),
        expanding=config.algo == "gaps" and (config.max_splits is None or config.max_splits > 0),
    )


def split_test_settings(config: Config) -> SplitTestSettings:
    return SplitTestSettings(config.alpha, config.candidates, config.min_angles, test=config.split_test,
                             correction=config.split_correction, window=config.split_window,
                             ess_floor=config.split_ess_floor)


def axis_order(config: Config, epoch: int, state_dim: int, rng: np.random.Generator) -> list[int]:
    """Round-robin: epoch e tries axis e mod dS first, then the others; or a random order."""
    if config.axis_order == "shuffle":
        return [int(a) for a in rng.permutation(state_dim)]
    return [(epoch + j) % state_dim for j in range(state_dim)]


def train(config: Config, recorder: Recorder | None = None, start: TrainState | None = None) -> TrainResult:
    """Train with `config`; events go to `recorder`. Raises ConfigError, TrainingDiverged.

    With `start` (a state at the beginning of iteration `start.iteration`, e.g. rebuilt from a
    record), training continues from there and RunStarted is not emitted again: the recorder
    already holds the run's beginning.
    """
    config = config.resolved()
    recorder = recorder or NullRecorder()
    env = make_env(config.env, threads=config.threads)
    settings = split_test_settings(config)
    if start is None:
        state = initial_state(config, env)
        policy = state.policy
        recorder.record(
            RunStarted(
                config=config,
                env_name=env.name,
                state_dim=env.state_dim,
                action_dim=env.action_dim,
                discrete_actions=env.discrete_actions,
                policy_kind=policy.kind,
                base_family=policy.base.kind if isinstance(policy, PiecewisePolicy) else "linear",
                params_per_region=policy.params_per_region,
                initial_params=policy.params.copy(),
                partition=getattr(policy, "partition", None),
                split_test=settings,
            )
        )
    else:
        state = start
    p = state.policy.params_per_region
    s = state  # the loop below reads and updates the state in place
    reason, message = "iterations", ""
    k = s.iteration
    evaluation = None
    try:
        for k in range(s.iteration, config.iterations):
            policy = s.policy
            batch = rollout(env, policy, config.batch, config.horizon, iteration_rng(config.seed, k, ROLLOUT_STREAM))
            scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
            grad = estimate_gradient(scores, batch.rewards, batch.alive, config.gamma, config.estimator, config.baseline,
                                     settings.baseline_form)
            returns = batch.returns(config.gamma)
            J = float(returns.mean())
            if not (np.isfinite(J) and np.isfinite(grad.mean).all()):
                reason = "diverged"
                message = f"iteration {k}: non-finite {'return' if not np.isfinite(J) else 'gradient'}; stopping"
                raise TrainingDiverged(message)
            stat = s.convergence.update(grad.mean, grad.per_trajectory)

            params_before = policy.params.copy()
            n_regions_before, acting_epoch = policy.n_regions, s.epoch
            grad_applied = grad.mean
            due = s.convergence.converged() or (
                config.max_epoch_iterations is not None and k - s.since + 1 >= config.max_epoch_iterations
            )
            if s.expanding and due:
                split = expand(policy, batch, grad, config, settings, s.epoch, k, p, recorder, list(s.window))
                if split is None:
                    s.failures, s.since = s.failures + 1, k + 1
                    s.convergence.reset()
                    if s.failures > config.expansion_retries:
                        s.expanding, s.expansion_stopped = False, "no valid split"
                else:
                    result, grad_applied, policy = split
                    s.optimizer.grow(np.arange(result.region * p, (result.region + 1) * p))
                    s.epoch, s.since = s.epoch + 1, k + 1
                    s.split_iterations.append(k)
                    s.convergence.reset()
                    recorder.record(
                        SplitApplied(
                            iteration=k,
                            new_epoch=s.epoch,
                            region=result.region,
                            new_region=policy.partition.n_regions - 1,
                            axis=result.axis,
                            threshold=result.threshold,
                            partition=policy.partition,
                            params_replicated=policy.params.copy(),
                            grad_left=result.grad_left,
                            grad_right=result.grad_right,
                        )
                    )
                    if config.max_splits is not None and len(s.split_iterations) >= config.max_splits:
                        s.expanding, s.expansion_stopped = False, "max splits"

            remember_window(s, config, k, batch, params_before)
            s.optimizer.step_size = scheduled_step(config.step_size, config.step_schedule, k)
            params_after = s.optimizer.step(policy.params, grad_applied)
            s.policy = policy.with_params(params_after)
            s.returns_history.append(J)
            s.iteration = k + 1
            recorder.record(
                IterationDone(
                    iteration=k,
                    epoch=acting_epoch,
                    seed_spawn_key=(k, ROLLOUT_STREAM),
                    batch=batch,
                    grad_mean=grad.mean,
                    grad_per_trajectory=grad.per_trajectory,
                    baseline=grad.baseline,
                    params_before=params_before,
                    grad_applied=grad_applied,
                    params_after=params_after.copy(),
                    optimizer_state=s.optimizer.state(),
                    J=J,
                    J_stderr=float(returns.std(ddof=1) / np.sqrt(len(returns))),
                    grad_norm=float(np.linalg.norm(grad.mean)),
                    convergence_statistic=stat,
                    n_regions_before=n_regions_before,
                    n_regions_after=s.policy.n_regions,
                    step_size=s.optimizer.step_size,
                )
            )
        if config.eval_episodes > 0:
            evaluation = evaluate_final(config, env, s.policy, s.iteration)
            recorder.record(evaluation)
    except TrainingDiverged:
        raise
    except KeyboardInterrupt:
        reason, message = "interrupted", f"interrupted during iteration {k}"
        raise
    except Exception as e:
        reason, message = "error", f"iteration {k}: {type(e).__name__}: {e}"
        raise
    finally:
        recorder.record(
            RunFinished(
                reason=reason,
                iterations=len(s.returns_history),
                n_splits=len(s.split_iterations),
                expansion_stopped=s.expansion_stopped,
                final_params=s.policy.params.copy(),
                partition=getattr(s.policy, "partition", None),
                final_J=s.returns_history[-1] if s.returns_history else float("nan"),
                message=message,
            )
        )
    return TrainResult(
        config, s.policy, np.array(s.returns_history), len(s.split_iterations), list(s.split_iterations), reason,
        s.expansion_stopped, evaluation,
    )


def evaluate_final(config: Config, env, policy, iterations: int) -> RunEvaluated:
    """The final policy on config.eval_episodes fresh episodes of its own seed stream."""
    key = evaluation_key(iterations)
    ev = evaluate(env, policy, config.eval_episodes, config.horizon, config.gamma, config.seed, key)
    low, high = ev.ci95
    return RunEvaluated(iterations, ev.episodes, key, ev.J, ev.stderr, low, high)


def remember_window(s: TrainState, config: Config, k: int, batch, params_before: np.ndarray) -> None:
    """Keep iteration k's batch for the next pooled search if it belongs to the window (an
    attempt at k restarted the window: s.since = k + 1), at most split_window - 1 of them."""
    if config.split_window <= 1 or not s.expanding:
        s.window.clear()
        return
    if k < s.since:
        s.window.clear()
        return
    s.window.append(WindowBatch(k, batch, params_before))
    while len(s.window) > config.split_window - 1:
        s.window.popleft()


def expand(policy: PiecewisePolicy, batch, grad, config: Config, settings, epoch: int, k: int, p: int, recorder,
           window: list[WindowBatch] | None = None):
    """Algorithm 1 lines 3-8 with Algorithm 2: the first valid split over ranked regions and axes.
    `window`: the convergence window's earlier batches, pooled when config.split_window > 1.

    Returns (search result, post-split gradient, expanded policy), or None if nothing is valid.
    """
    m = policy.partition.n_regions
    variances = region_variances(grad.per_trajectory, m, p)
    rng = iteration_rng(config.seed, k, SEARCH_STREAM)
    pool = None
    if config.split_window > 1:
        c = config
        pool = pool_window(policy, k, batch, list(window or []), c.split_window, c.split_ess_floor, c.gamma,
                           c.estimator, c.baseline, settings.baseline_form)
    attempt = 0
    for rank, region in enumerate(np.argsort(-variances, kind="stable")):
        region = int(region)
        in_region = region_steps(batch, region)
        for axis in axis_order(config, epoch, policy.partition.state_dim, rng):
            steps = sample_candidates(in_region, config.gamma, config.candidates, rng)
            result = evaluate_candidates(batch, grad, region, p, axis, steps, settings, pool)
            recorder.record(SplitSearched(k, epoch, attempt, rank, float(variances[region]), result, settings))
            attempt += 1
            if result.found:
                block = grad.mean[region * p : (region + 1) * p]
                scale = np.abs(grad.per_trajectory[:, region * p : (region + 1) * p]).max(initial=0.0)
                if not np.allclose(result.grad_left + result.grad_right, block, rtol=0.0, atol=1e-10 * scale):
                    raise RuntimeError(f"iteration {k}: Lemma 3.1 identity violated (left + right != parent)")
                new_policy = policy.split(region, axis, result.threshold)
                post = grad.mean.copy()
                post[region * p : (region + 1) * p] = result.grad_left
                return result, np.concatenate([post, result.grad_right]), new_policy
    return None
