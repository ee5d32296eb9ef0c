"""Fresh-episode evaluation of a recorded policy, on the same seed stream as the run's own.

`gaps.train` ends every completed run by evaluating its final policy on `eval_episodes` fresh
episodes drawn from `SeedSequence(seed, spawn_key=(iterations, 2))` and records the result on
`/run/evaluation`. `evaluate(run)` with no other argument repeats exactly that computation, so
a record's evaluation can be re-derived by anyone holding it; other iterations, episode counts
and seeds give other evaluations on the same kind of stream.
"""

from __future__ import annotations

from dataclasses import dataclass

from gaps.config import MAX_EVAL_EPISODES
from gaps.envs import env_preset, make_env
from gaps.evaluate import evaluate as rollout_evaluation
from gaps.train import evaluation_key

from .run import Run

MAX_EPISODES = MAX_EVAL_EPISODES  # (the cap of gaps train --eval-episodes too)


@dataclass(frozen=True)
class PolicyEvaluation:
    iteration: int  # the policy that collected batch `iteration` (n_iterations: the final policy)
    episodes: int
    seed: int
    seed_spawn_key: tuple[int, ...]
    J: float
    J_stderr: float
    ci95_low: float
    ci95_high: float
    matches_record: bool | None  # equal to the recorded /run/evaluation (None: nothing comparable recorded)

    def as_dict(self) -> dict:
        return {
            "iteration": self.iteration, "episodes": self.episodes, "seed": self.seed,
            "seed_spawn_key": list(self.seed_spawn_key), "J": self.J, "J_stderr": self.J_stderr,
            "ci95": [self.ci95_low, self.ci95_high], "matches_record": self.matches_record,
        }


def evaluate(
    run: Run,
    episodes: int | None = None,
    seed: int | None = None,
    *,
    iteration: int | None = None,
    epoch: int | None = None,
) -> PolicyEvaluation:
    """J of the policy at `iteration` / `epoch` (default: the final one) on fresh episodes.

    episodes: default the recorded evaluation's count, else the run's `eval_episodes` or its
    preset's. seed: default the run's seed. The stream is SeedSequence(seed, spawn_key=(k, 2))
    for the policy after k iterations, as in training, so the defaults reproduce the recorded
    `/run/evaluation` exactly.
    """
    k = run.n_iterations if iteration is None and epoch is None else run.resolve(iteration, epoch)
    c = run.config
    recorded = run.evaluation
    if episodes is None:
        if recorded is not None:
            episodes = recorded.episodes
        else:
            episodes = c.eval_episodes or env_preset(c.env).eval_episodes
    if not 2 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 2..{MAX_EPISODES}; got {episodes}")
    seed = c.seed if seed is None else seed
    if seed < 0:
        raise ValueError(f"seed must be >= 0; got {seed}")
    key = evaluation_key(k)
    policy = run.policy_at(iteration=k)
    ev = rollout_evaluation(make_env(c.env, threads=c.threads), policy, episodes, c.horizon, c.gamma, seed, key)
    low, high = ev.ci95
    comparable = (recorded is not None and recorded.iterations == k and recorded.episodes == episodes
                  and seed == c.seed and tuple(recorded.seed_spawn_key) == key)
    matches = (recorded.J == ev.J and recorded.J_stderr == ev.stderr) if comparable else None
    return PolicyEvaluation(k, ev.episodes, seed, key, ev.J, ev.stderr, low, high, matches)
