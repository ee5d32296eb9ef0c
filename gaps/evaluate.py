"""Monte Carlo evaluation of a policy: fresh rollouts, mean discounted return and its 95% CI."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .envs import BatchEnv
from .rollout import rollout


@dataclass(frozen=True)
class Evaluation:
    J: float
    stderr: float
    episodes: int

    @property
    def ci95(self) -> tuple[float, float]:
        half = 1.959963984540054 * self.stderr
        return self.J - half, self.J + half


def evaluate(
    env: BatchEnv,
    policy,
    episodes: int,
    horizon: int,
    gamma: float,
    seed: int,
    spawn_key: tuple[int, ...] = (),
    chunk: int = 100_000,
) -> Evaluation:
    """Roll out `episodes` fresh episodes from SeedSequence(seed, spawn_key) (in chunks to bound memory)."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=spawn_key)))
    returns = np.concatenate(
        [rollout(env, policy, min(chunk, episodes - i), horizon, rng).returns(gamma) for i in range(0, episodes, chunk)]
    )
    return Evaluation(float(returns.mean()), float(returns.std(ddof=1) / np.sqrt(len(returns))), len(returns))
