"""Pooled split searches (issue 22): the convergence window's batches, importance-weighted.

When an expansion is tried at iteration k, the gradient has converged over the last W
iterations, whose batches were drawn by nearly the same policy. A pooled search runs on the
last L <= K of them (`--split-window K`), each trajectory i, drawn at iteration j by theta_j,
weighted to the searching parameters theta_k:

    w_i = pi_theta_k(tau_i) / pi_theta_j(tau_i) = prod_t pi_theta_k(a_t | s_t) / pi_theta_j(a_t | s_t)

(the environment's transition densities cancel). For the Gaussian piecewise policies this is
exact: log w_i = sum_t (|a_t - theta_j[m_t]|^2 - |a_t - theta_k[m_t]|^2) / (2 sigma^2) over the
trajectory's steps, m_t its region (softmax: the log-probability difference). E_theta_j[w g] =
E_theta_k[g], so the weighted left/right gradients w_i g_l_i, w_i g_r_i (Lemma 3.1 at theta_k,
with the scores at theta_k and an importance-weighted baseline) are unbiased for the
searching policy's, and trajectories of different iterations are independent given the
parameters that drew them.

Which batches: those of the current convergence window -- drawn since the last expansion
attempt (a split, or a failed attempt, restarts the window), hence all of one epoch and one
partition; at most K of them, the searching iteration's own included. An epoch boundary
(a split) therefore always ends a pool: batches of another partition are never pooled (they
could be re-weighted, but their regions would have to be recomputed; the issue asks for the
epoch's). A pool can hold fewer than K batches: when the window has run fewer than K
iterations (K > --convergence-window, or --max-epoch-iterations), or when the weights degenerate:

ESS floor: the Kish effective sample size (sum w)^2 / sum w^2 of every batch's own weights
(ESS_b) and of the last L batches together (ESS_L) is computed for every L = 1..(available);
the pool is the longest window whose batches all have ESS_b >= ess_floor x N and whose
ESS_L >= ess_floor x L N (`--split-ess-floor`, default 0.5). The per-batch condition is
needed: a batch drawn far from theta_k has weights that all but vanish, so it barely lowers
the pooled ESS_L (its trajectories simply drop out), yet the mean of its unnormalized weights
is then the estimate of a rare event, right only on average. L = 1 (the searching iteration's
own batch, all weights exactly 1) always qualifies, so a search whose earlier batches weigh
too unevenly falls back to the paper's single batch; the record names the pooled iterations,
every ESS_L and every ESS_b (`/split/search`), so a fallback is visible.

Only the searched region's parameter block is needed: the baseline of eq. 39 is per
component, so a region's pooled per-step terms come from that region's scores alone
(`PooledWindow.region_terms`, computed once per region of an attempt).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .gpomdp import GradientEstimate, estimate_gradient
from .rollout import Batch


@dataclass(frozen=True)
class WindowBatch:
    """One earlier batch of the convergence window: its iteration, samples and the parameters that drew it."""

    iteration: int
    batch: Batch
    params: np.ndarray  # (D,) flat params_before of that iteration


@dataclass(frozen=True)
class PoolInfo:
    """What a pooled search ran on (recorded on /split/search)."""

    iterations: np.ndarray  # (L,) int64, oldest first; the last is the searching iteration
    ess: float  # effective sample size of the pooled weights
    window_ess: np.ndarray  # (A,) ESS of the last 1..A available batches (A >= L)
    log_weights: np.ndarray  # (L N,) log w_i, trajectories in pool order (iterations oldest first)
    batch_ess: np.ndarray  # (A,) ESS of each available batch's own weights, oldest first

    @property
    def trajectories(self) -> int:
        return len(self.log_weights)


def effective_sample_size(log_weights: np.ndarray) -> float:
    """Kish's (sum w)^2 / sum w^2, computed from log weights without overflow."""
    if len(log_weights) == 0:
        return 0.0
    w = np.exp(log_weights - log_weights.max())
    return float(w.sum() ** 2 / (w * w).sum())


def window_ess(log_weights: np.ndarray, batch_size: int) -> np.ndarray:
    """(A,) ESS of the last L = 1..A batches of A * batch_size log weights (oldest batch first).

    Per batch b, s1_b = sum exp(lw - m_b) and s2_b = sum exp(2 (lw - m_b)) with m_b the batch's
    largest log weight; a window of batches combines them around its own largest m, so no
    window over- or underflows whatever the scale of the weights."""
    lw = log_weights.reshape(-1, batch_size)
    a = len(lw)
    m = lw.max(axis=1)
    e = np.exp(lw - m[:, None])
    s1, s2 = e.sum(axis=1), (e * e).sum(axis=1)
    member = np.arange(a)[None, :] >= (a - 1 - np.arange(a))[:, None]  # (L-1, b): batch b in the last L
    top = np.where(member, m[None, :], -np.inf).max(axis=1)
    shift = np.where(member, np.exp(m[None, :] - top[:, None]), 0.0)
    return (shift @ s1) ** 2 / ((shift * shift) @ s2)


def batch_ess(log_weights: np.ndarray, batch_size: int) -> np.ndarray:
    """(A,) Kish ESS of each batch's own weights (oldest batch first)."""
    lw = log_weights.reshape(-1, batch_size)
    e = np.exp(lw - lw.max(axis=1, keepdims=True))
    return e.sum(axis=1) ** 2 / (e * e).sum(axis=1)


def pooled_window_length(window: np.ndarray, batches: np.ndarray, batch_size: int, floor: float) -> int:
    """The longest L whose batches all have ESS_b >= floor x N and whose ESS_L >= floor x L N
    (`window`: ESS_L for L = 1..A; `batches`: ESS_b oldest first). L = 1 always qualifies."""
    lengths = np.arange(1, len(window) + 1)
    every_batch = np.logical_and.accumulate((batches >= floor * batch_size)[::-1])  # the last L batches all pass
    ok = (window >= floor * lengths * batch_size) & every_batch
    ok[0] = True
    return int(lengths[ok].max())


@dataclass
class PooledWindow:
    """The pool of one expansion attempt: concatenated samples, weights, and per-region terms."""

    policy: object  # the searching PiecewisePolicy (theta_k)
    batch: Batch  # (L N trajectories), pool order
    weights: np.ndarray  # (L N,)
    info: PoolInfo
    gamma: float
    estimator: str
    baseline: str
    baseline_form: str
    _terms: dict = field(default_factory=dict, repr=False)

    def region_terms(self, region: int, params_per_region: int) -> GradientEstimate:
        """The importance-weighted GPOMDP estimate of region `region`'s block over the pool
        (per-step terms unweighted, see `gaps.gpomdp.estimate_gradient`); cached per region."""
        if region not in self._terms:
            b = self.batch
            scores = self.policy.block_scores(b.actions, b.regions, region)
            self._terms[region] = estimate_gradient(scores, b.rewards, b.alive, self.gamma, self.estimator,
                                                    self.baseline, self.baseline_form, weights=self.weights)
        return self._terms[region]


def pool_window(policy, iteration: int, batch: Batch, earlier: list[WindowBatch], window: int, ess_floor: float,
                gamma: float, estimator: str, baseline: str, baseline_form: str) -> PooledWindow:
    """The pool of a search at `iteration` (policy = theta_k, batch = its own samples) from the
    window's `earlier` batches (oldest first, all of this epoch): at most `window` batches in
    all, shortened by the ESS floor (module docstring)."""
    earlier = earlier[len(earlier) - min(len(earlier), window - 1):] if window > 1 else []
    n = batch.n
    if any(e.batch.n != n or e.batch.horizon != batch.horizon for e in earlier):
        raise ValueError("the batches of a pooled window must have the same shape")
    theta_rows = policy.theta.shape
    thetas = np.stack([np.asarray(e.params, dtype=float).reshape(theta_rows) for e in earlier] + [policy.theta])
    parts = [e.batch for e in earlier] + [batch]
    pooled = Batch(*(np.concatenate([getattr(b, name) for b in parts]) for name in
                     ("states", "actions", "rewards", "alive", "regions")))
    drawn_by = np.repeat(np.arange(len(parts)), n)
    log_w = policy.trajectory_log_ratio(thetas, drawn_by, pooled.actions, pooled.regions, pooled.alive)
    log_w[drawn_by == len(parts) - 1] = 0.0  # the searching iteration's own batch (exactly 0 anyway)
    ess, own_ess = window_ess(log_w, n), batch_ess(log_w, n)
    length = pooled_window_length(ess, own_ess, n, ess_floor)
    keep = slice((len(parts) - length) * n, None)
    if length < len(parts):
        pooled = Batch(*(getattr(pooled, name)[keep] for name in ("states", "actions", "rewards", "alive", "regions")))
    log_w = log_w[keep]
    iterations = np.array([e.iteration for e in earlier] + [iteration], dtype=np.int64)[len(parts) - length:]
    info = PoolInfo(iterations, float(ess[length - 1]), ess, log_w, own_ess)
    return PooledWindow(policy, pooled, np.exp(log_w), info, gamma, estimator, baseline, baseline_form)
