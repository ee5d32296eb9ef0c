"""Collect a batch of N trajectories of H steps, all N stepped together."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .envs import BatchEnv


@dataclass(frozen=True)
class Batch:
    """One iteration's samples, as arrays.

    states  (N, H+1, dS)  states[:, t] is the state in which action t was taken; states[:, H]
                          is the final state.
    actions (N, H, dA)
    rewards (N, H)        reward of step t, computed on states[:, t] (0 where not alive)
    alive   (N, H) bool   step t was taken: the episode had not terminated before t
    regions (N, H) int    region of states[:, t] under the policy that acted
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    alive: np.ndarray
    regions: np.ndarray

    @property
    def n(self) -> int:
        return self.rewards.shape[0]

    @property
    def horizon(self) -> int:
        return self.rewards.shape[1]

    def returns(self, gamma: float) -> np.ndarray:
        """Discounted return of each trajectory, (N,)."""
        return (self.rewards * gamma ** np.arange(self.horizon)).sum(axis=1)


def rollout(env: BatchEnv, policy, n: int, horizon: int, rng: np.random.Generator) -> Batch:
    """Roll `policy` out in `env` for n episodes of at most `horizon` steps."""
    s = env.reset(n, rng)
    states = np.empty((n, horizon + 1, env.state_dim))
    actions = np.empty((n, horizon, env.action_dim))
    rewards = np.empty((n, horizon))
    terminated = np.empty((n, horizon), dtype=bool)
    regions = np.empty((n, horizon), dtype=np.int64)
    for t in range(horizon):
        states[:, t] = s
        a, regions[:, t] = policy.act(s, rng)
        s, rewards[:, t], terminated[:, t] = env.step(a, rng)
        actions[:, t] = a
    states[:, horizon] = s
    # Step t is taken while no earlier step terminated the episode.
    alive = np.ones((n, horizon), dtype=bool)
    np.logical_not(np.logical_or.accumulate(terminated[:, :-1], axis=1), out=alive[:, 1:])
    rewards[~alive] = 0.0
    return Batch(states, actions, rewards, alive, regions)
