"""Policies: linear Gaussian (the GPOMDP baseline) and piecewise policies (Definitions 1-2).

A policy exposes its parameters as one flat vector (what the optimizer and the gradient see)
and computes per-step score vectors ``grad_theta log pi(a_t | s_t)`` for a whole batch at once.

A piecewise policy is a `Partition` plus one parameter row per region for a *base family*:
`GaussianMean` (constant-mean Gaussian, the paper's piecewise-constant Gaussian) or `Softmax`
(the discrete policy of the paper's two-state example, eqs. 6-7). The flat parameter vector is
``theta.ravel()`` with theta of shape (M, P): region m owns entries m*P .. m*P+P-1.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from .partition import Partition


class BaseFamily(Protocol):
    """The simple policy deployed in each region: parameters of size P per region."""

    kind: str
    n_params: int  # P

    def sample(self, theta_rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """theta_rows (N, P) -> actions (N, dA)."""
        ...

    def score(self, theta_rows: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """grad_theta log pi(a | theta) for (..., P) parameter rows and (..., dA) actions."""
        ...

    def log_prob(self, theta_rows: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """log pi(a | theta) up to a constant that does not depend on theta, (...) for (..., P) rows."""
        ...


@dataclass(frozen=True)
class GaussianMean:
    """N(theta, sigma^2 I): theta is the region's constant action mean (dA values)."""

    action_dim: int
    sigma: float
    kind: str = "gaussian"

    @property
    def n_params(self) -> int:
        return self.action_dim

    def sample(self, theta_rows, rng):
        return theta_rows + self.sigma * rng.standard_normal(theta_rows.shape)

    def score(self, theta_rows, actions):
        return (actions - theta_rows) / self.sigma**2

    def log_prob(self, theta_rows, actions):
        # (the normalising constant -dA log(sigma sqrt(2 pi)) is the same for every theta)
        return -0.5 * (((actions - theta_rows) / self.sigma) ** 2).sum(axis=-1)


@dataclass(frozen=True)
class Softmax:
    """Categorical policy over n actions with logits (theta_1..theta_{n-1}, 0).

    With two actions this is eq. 6: pi(a1) = exp(theta) / (1 + exp(theta)). Actions are stored
    as the action index in a (..., 1) float array.
    """

    n_actions: int = 2
    kind: str = "softmax"

    @property
    def n_params(self) -> int:
        return self.n_actions - 1

    def _probs(self, theta_rows):
        logits = np.concatenate([theta_rows, np.zeros(theta_rows.shape[:-1] + (1,))], axis=-1)
        logits = logits - logits.max(axis=-1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=-1, keepdims=True)

    def sample(self, theta_rows, rng):
        cdf = np.cumsum(self._probs(theta_rows), axis=-1)
        u = rng.random((len(theta_rows), 1))
        return (u > cdf[:, :-1]).sum(axis=-1, keepdims=True).astype(float)

    def score(self, theta_rows, actions):
        probs = self._probs(theta_rows)[..., :-1]
        onehot = actions.astype(np.int64) == np.arange(self.n_actions - 1)
        return onehot - probs

    def log_prob(self, theta_rows, actions):
        logits = np.concatenate([theta_rows, np.zeros(theta_rows.shape[:-1] + (1,))], axis=-1)
        top = logits.max(axis=-1, keepdims=True)
        log_norm = top[..., 0] + np.log(np.exp(logits - top).sum(axis=-1))
        chosen = np.take_along_axis(logits, actions.astype(np.int64), axis=-1)[..., 0]
        return chosen - log_norm


def _one_or_batch(states, dim: int) -> tuple[np.ndarray, bool]:
    """(N, dS) states and whether one state was given: a (dS,) array (or a number when dS = 1)."""
    s = np.asarray(states, dtype=float)
    single = s.ndim <= 1
    s = s.reshape(1, dim) if single else s
    if s.ndim != 2 or s.shape[1] != dim:
        raise ValueError(f"states must have shape ({dim},) or (N, {dim}); got {np.shape(states)}")
    return s, single


def _array_text(a: np.ndarray) -> str:
    text = np.array2string(np.asarray(a), precision=4, suppress_small=True, separator=", ", threshold=12,
                           max_line_width=10**6)
    return " ".join(text.split())


@dataclass(frozen=True)
class LinearGaussian:
    """a = K s + sigma * eps, K of shape (dA, dS). The flat parameter vector is K.ravel()."""

    K: np.ndarray
    sigma: float
    kind: str = "linear"

    @property
    def n_params(self) -> int:
        return self.K.size

    @property
    def params(self) -> np.ndarray:
        return self.K.ravel()

    @property
    def n_regions(self) -> int:
        return 1

    @property
    def params_per_region(self) -> int:
        return self.K.size

    def with_params(self, flat: np.ndarray) -> "LinearGaussian":
        return LinearGaussian(np.asarray(flat, dtype=float).reshape(self.K.shape), self.sigma, self.kind)

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Actions (N, dA) for states (N, dS); the region index is 0 for every state."""
        mean = states @ self.K.T
        return mean + self.sigma * rng.standard_normal(mean.shape), np.zeros(len(states), dtype=np.int64)

    def mean_action(self, states: np.ndarray) -> np.ndarray:
        return states @ self.K.T

    def predict(self, states, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions for one state (dS,) -> (dA,) or a batch (N, dS) -> (N, dA), as SB3's `predict`
        (which also returns a recurrent state; this returns the actions only): the mean action
        K s, or (deterministic=False) a draw from the policy with `rng`."""
        s, single = _one_or_batch(states, self.K.shape[1])
        if deterministic:
            a = self.mean_action(s)
        elif rng is None:
            raise ValueError("predict(deterministic=False) needs rng, a numpy Generator")
        else:
            a = self.act(s, rng)[0]
        return a[0] if single else a

    def __repr__(self) -> str:
        return f"LinearGaussian(K={_array_text(self.K)}, sigma={self.sigma:.4g})"

    def step_scores(self, states, actions, regions) -> np.ndarray:
        """(N, H, dA*dS): d/dK log N(a; K s, sigma^2) = ((a - K s) / sigma^2) s'."""
        resid = (actions - states @ self.K.T) / self.sigma**2
        return (resid[..., :, None] * states[..., None, :]).reshape(*states.shape[:-1], -1)


@dataclass(frozen=True)
class PiecewisePolicy:
    """pi(.|s) = base(theta[region(s)]), Definition 1; with `GaussianMean`, Definition 2."""

    partition: Partition
    theta: np.ndarray  # (M, P)
    base: BaseFamily
    kind: str = "piecewise"

    @property
    def n_params(self) -> int:
        return self.theta.size

    @property
    def params(self) -> np.ndarray:
        return self.theta.ravel()

    @property
    def n_regions(self) -> int:
        return self.theta.shape[0]

    @property
    def params_per_region(self) -> int:
        return self.theta.shape[1]

    @property
    def sigma(self) -> float | None:
        return getattr(self.base, "sigma", None)

    def with_params(self, flat: np.ndarray) -> "PiecewisePolicy":
        # (direct construction: dataclasses.replace costs more than a GAPS iteration's update)
        return PiecewisePolicy(self.partition, np.asarray(flat, dtype=float).reshape(self.theta.shape), self.base,
                               self.kind)

    def act(self, states, rng):
        regions = self.partition.locate(states)
        return self.base.sample(self.theta[regions], rng), regions

    def mean_action(self, states: np.ndarray) -> np.ndarray:
        return self.theta[self.partition.locate(states)]

    def predict(self, states, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions for one state (dS,) -> (dA,) or a batch (N, dS) -> (N, dA), as SB3's `predict`
        (which also returns a recurrent state; this returns the actions only): the region's mean
        action (softmax: its most probable action index), or (deterministic=False) a draw with `rng`."""
        s, single = _one_or_batch(states, self.partition.state_dim)
        if not deterministic:
            if rng is None:
                raise ValueError("predict(deterministic=False) needs rng, a numpy Generator")
            a = self.act(s, rng)[0]
        elif self.base.kind == "softmax":
            rows = self.theta[self.partition.locate(s)]
            logits = np.concatenate([rows, np.zeros((len(rows), 1))], axis=1)
            a = logits.argmax(axis=1)[:, None].astype(float)
        else:
            a = self.mean_action(s)
        return a[0] if single else a

    def __repr__(self) -> str:
        p = self.partition
        base = (f"softmax over {self.base.n_actions} actions" if self.base.kind == "softmax"
                else f"Gaussian means (dA={self.theta.shape[1]}), sigma={self.sigma:.4g}")
        return f"PiecewisePolicy({self.n_regions} regions of a {p.state_dim}-D state, {base}, theta={_array_text(self.theta)})"

    def step_scores(self, states, actions, regions) -> np.ndarray:
        """(N, H, M*P): the base score placed in the block of the region each step was in."""
        n, h = regions.shape
        m, p = self.theta.shape
        dense = np.zeros((n, h, m, p))
        dense[np.arange(n)[:, None], np.arange(h)[None, :], regions] = self.base.score(self.theta[regions], actions)
        return dense.reshape(n, h, m * p)

    def block_scores(self, actions, regions, region: int) -> np.ndarray:
        """(N, H, P): the block of region `region` of `step_scores` (zero at steps elsewhere)."""
        inside = (regions == region)[..., None]
        return np.where(inside, self.base.score(self.theta[region], actions), 0.0)

    def trajectory_log_ratio(self, thetas: np.ndarray, batches: np.ndarray, actions, regions, alive) -> np.ndarray:
        """log pi_self(tau_i) - log pi_theta(tau_i) of N trajectories, (N,): the log importance
        weight of trajectory i, drawn by the policy with parameters thetas[batches[i]] (rows
        (M, P)) under this partition, to this policy. Exact: the environment's transition
        densities cancel, and so does the base family's normalising constant.
        actions (N, H, dA), regions (N, H), alive (N, H); thetas (B, M, P), batches (N,)."""
        own = self.base.log_prob(self.theta[regions], actions)
        other = self.base.log_prob(thetas[batches[:, None], regions], actions)
        return np.where(alive, own - other, 0.0).sum(axis=1)

    def split(self, region: int, axis: int, threshold: float) -> "PiecewisePolicy":
        """Replicate region's parameters into both children (theta' equivalent to theta, Sec. 3)."""
        return replace(
            self,
            partition=self.partition.split(region, axis, threshold),
            theta=np.vstack([self.theta, self.theta[region]]),
        )


Policy = LinearGaussian | PiecewisePolicy
