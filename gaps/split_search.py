"""Split search (Algorithm 2, phases 2-4): candidates, left/right gradients, test, selection.

Everything is computed from the pre-split batch (Lemma 3.1). For a region E with parameter
block B and per-step gradient terms phi (see `gpomdp`), a threshold c on axis xi gives

    g_left_i(c)  = sum over steps t of trajectory i in E with s_t[xi] <= c of phi_{i,t,B}
    g_right_i(c) = the same sum over s_t[xi] > c,

so children share the parent's baseline and g_left + g_right = g_parent on the samples.
All K candidates are evaluated at once: the region's steps are sorted by (trajectory, s[xi]),
cumulative-summed per trajectory, and one `searchsorted` finds, for every (candidate,
trajectory) pair, how many of the trajectory's steps fall left. The rounding scales of the
split test's zero rule (`gaps.split_test`) ride along in the same pass, stacked after phi.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gpomdp import GradientEstimate
from .pooling import PooledWindow, PoolInfo
from .rollout import Batch
from .split_test import SplitTest, SplitTestSettings, split_test, zero_sides


def region_steps(batch: Batch, region: int) -> np.ndarray:
    """(N, H) mask of the steps taken inside `region` (only alive steps)."""
    return batch.alive & (batch.regions == region)


def sample_candidates(
    in_region: np.ndarray, gamma: float, k: int, rng: np.random.Generator
) -> np.ndarray:
    """k (trajectory, t) pairs drawn with replacement from the steps in `in_region`.

    The probability of step t is proportional to gamma^t (1 - gamma): the discounted state
    visitation within each trajectory, restricted to the region; uniform over t when gamma = 1.
    Only states s_t with t < H at which an action was taken (alive) can be drawn.
    Returns an int array (k, 2); empty (0, 2) when the region has no steps.
    """
    weights = in_region * gamma ** np.arange(in_region.shape[1])
    total = weights.sum()
    if total <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    flat = rng.choice(weights.size, size=k, replace=True, p=(weights / total).ravel())
    return np.stack(np.unravel_index(flat, weights.shape), axis=1).astype(np.int64)


DENSE_WIDTH = 64  # up to this many steps per trajectory in the region, count by comparison (see below)


def candidate_gradients(
    coordinate: np.ndarray, in_region: np.ndarray, phi: np.ndarray, thresholds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory left/right gradients for every threshold.

    coordinate (N, H): s_t[xi]; in_region (N, H) bool; phi (N, H, P): per-step terms of the
    region's parameter block (or any per-step terms to be summed the same way, e.g. phi stacked
    with its rounding scales); thresholds (K,). Returns left, right, each (K, N, P).
    """
    n, _, p = phi.shape
    counts = in_region.sum(axis=1)
    width = int(counts.max(initial=0))
    # Each trajectory's steps in the region sorted by s[xi] (stable: ties keep the step order),
    # the others (NaN) after them: row i's first counts[i] entries, in an (N, L) layout.
    x = np.where(in_region, coordinate, np.nan)
    order = np.argsort(x, axis=1, kind="stable")[:, :width]
    x = np.take_along_axis(x, order, axis=1)
    inside = np.arange(width)[None, :] < counts[:, None]
    # Per-trajectory prefix sums, so that each left sum is a partial sum of that trajectory's
    # own terms (rounding relative to the trajectory only).
    padded = np.where(inside[..., None], np.take_along_axis(phi, order[..., None], axis=1), 0.0)
    prefix = np.zeros((n, width + 1, p))
    np.cumsum(padded, axis=1, out=prefix[:, 1:])
    suffix = np.zeros((n, width + 1, p))
    suffix[:, :width] = np.cumsum(padded[:, ::-1], axis=1)[:, ::-1]
    n_left = _count_left(x, inside, counts, thresholds)  # (K, N): steps with s[xi] <= c
    flat = np.arange(n)[None, :] * (width + 1) + n_left
    return (np.take(prefix.reshape(-1, p), flat, axis=0), np.take(suffix.reshape(-1, p), flat, axis=0))


def _count_left(x: np.ndarray, inside: np.ndarray, counts: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(K, N) number of each trajectory's sorted region values x (N, L) that are <= each threshold.

    Few steps per trajectory: compared directly (NaN padding compares False). Many: one global
    ranking and a search per (candidate, trajectory) -- s <= c iff rank(s) <= #{values <= c}."""
    if x.shape[1] <= DENSE_WIDTH:  # (K, L, N): the sum over L runs along contiguous rows of N
        return (np.ascontiguousarray(x.T)[None] <= thresholds[:, None, None]).sum(axis=1, dtype=np.int64)
    n = len(x)
    traj = np.nonzero(inside)[0]  # grouped by trajectory, sorted within each
    values = x[inside]
    q = len(values)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    x_sorted = np.sort(values)
    key = traj * (q + 1) + np.searchsorted(x_sorted, values, side="right")  # increasing along the layout
    n_below = np.searchsorted(x_sorted, thresholds, side="right")  # (K,)
    query = np.arange(n)[None, :] * (q + 1) + n_below[:, None]
    return np.searchsorted(key, query, side="right") - start[None, :]


@dataclass(frozen=True)
class SplitSearchResult:
    """One search: a region, an axis, K candidates and their statistics."""

    region: int
    axis: int
    candidate_steps: np.ndarray  # (K, 2) int: (trajectory, t) of each sampled candidate state
    thresholds: np.ndarray  # (K,) s_t[axis] of each candidate
    test: SplitTest  # per-candidate statistics and the decision, arrays (K,)
    norm_left: np.ndarray  # (K,) ||mean_i g_left_i||
    norm_right: np.ndarray  # (K,)
    chosen: int  # index of the selected candidate, -1 if none is valid
    grad_left: np.ndarray  # (P,) mean left gradient of the chosen candidate over this iteration's batch (empty if none)
    grad_right: np.ndarray  # (P,)
    chosen_angles: np.ndarray  # (N,) angle of each (pooled) trajectory for the chosen candidate (NaN: excluded)
    pool: PoolInfo | None = None  # a pooled search (--split-window > 1): what it ran on

    @property
    def found(self) -> bool:
        return self.chosen >= 0

    @property
    def threshold(self) -> float:
        return float(self.thresholds[self.chosen]) if self.found else float("nan")


def evaluate_candidates(
    batch: Batch,
    grad: GradientEstimate,
    region: int,
    params_per_region: int,
    axis: int,
    candidate_steps: np.ndarray,
    settings: SplitTestSettings,
    pool: PooledWindow | None = None,
) -> SplitSearchResult:
    """Phases 3-4 for given candidate states: gradients, split test (`settings.test`,
    `settings.correction`), selection by ||g_l|| + ||g_r|| among the valid ones (the paper's,
    for every test). With `pool` (a pooled search, `gaps.pooling`), the candidates are still
    states of this iteration's batch, and the test and the selection run on the pool."""
    thresholds = batch.states[candidate_steps[:, 0], candidate_steps[:, 1], axis]
    return evaluate_thresholds(batch, grad, region, params_per_region, axis, thresholds, settings, candidate_steps,
                               pool)


def evaluate_thresholds(
    batch: Batch,
    grad: GradientEstimate,
    region: int,
    params_per_region: int,
    axis: int,
    thresholds: np.ndarray,
    settings: SplitTestSettings,
    candidate_steps: np.ndarray | None = None,
    pool: PooledWindow | None = None,
) -> SplitSearchResult:
    """`evaluate_candidates` for arbitrary thresholds (e.g. a grid); candidate_steps -1 if not states."""
    if candidate_steps is None:
        candidate_steps = np.full((len(thresholds), 2), -1, dtype=np.int64)
    p = params_per_region
    block = slice(region * p, (region + 1) * p)
    if pool is None:
        g = side_gradients(batch, grad.step_terms[:, :, block], grad.rounding_scale_block(block, settings.zero_rule),
                           region, axis, thresholds, settings.zero_rule)
        weights = None
    else:
        terms = pool.region_terms(region, p)
        g = side_gradients(pool.batch, terms.step_terms, terms.rounding_scale_block(slice(None), settings.zero_rule),
                           region, axis, thresholds, settings.zero_rule)
        weights = pool.weights
    left, right, zero_left, zero_right = g
    test, angles = split_test(left, right, zero_left, zero_right, settings, weights)
    if weights is None:
        mean_left, mean_right = left.mean(axis=1), right.mean(axis=1)
    else:  # the importance-sampling estimates of the searching policy's E g_l, E g_r
        mean_left, mean_right = (np.einsum("knp,n->kp", x, weights) / len(weights) for x in (left, right))
    norm_left = np.linalg.norm(mean_left, axis=1)
    norm_right = np.linalg.norm(mean_right, axis=1)
    score = np.where(test.valid, norm_left + norm_right, -np.inf)
    chosen = int(np.argmax(score)) if test.valid.any() else -1
    empty = np.zeros(0)
    if chosen >= 0 and pool is not None:  # the update's post-split gradient: this iteration's batch (Lemma 3.1)
        own_left, own_right = candidate_gradients(batch.states[:, :-1, axis], region_steps(batch, region),
                                                  grad.step_terms[:, :, block], thresholds[chosen:chosen + 1])
        grad_left, grad_right = own_left[0].mean(axis=0), own_right[0].mean(axis=0)
    elif chosen >= 0:
        grad_left, grad_right = mean_left[chosen], mean_right[chosen]
    else:
        grad_left = grad_right = empty
    return SplitSearchResult(
        region=region,
        axis=axis,
        candidate_steps=candidate_steps,
        thresholds=thresholds,
        test=test,
        norm_left=norm_left,
        norm_right=norm_right,
        chosen=chosen,
        grad_left=grad_left,
        grad_right=grad_right,
        chosen_angles=angles[chosen] if chosen >= 0 else np.full(left.shape[1], np.nan),
        pool=None if pool is None else pool.info,
    )


def side_gradients(batch: Batch, terms: np.ndarray, scale: np.ndarray | None, region: int, axis: int,
                   thresholds: np.ndarray, zero_rule: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(left, right, zero_left, zero_right) of every candidate: per-trajectory side gradients
    (K, N, P) of the region's per-step `terms` (N, H, P) and which are zero under `zero_rule`
    (`scale`: the terms' rounding scales, None for the exact rule), summed in one sorted pass."""
    p = terms.shape[-1]
    if scale is not None:
        terms = np.concatenate([terms, scale], axis=-1)
    left, right = candidate_gradients(batch.states[:, :-1, axis], region_steps(batch, region), terms, thresholds)
    (left, scale_left), (right, scale_right) = (
        (x[..., :p], x[..., p:] if scale is not None else None) for x in (left, right))
    zero_left = zero_sides(left, scale_left, zero_rule, batch.n, batch.horizon)
    zero_right = zero_sides(right, scale_right, zero_rule, batch.n, batch.horizon)
    return left, right, zero_left, zero_right


def region_variances(per_trajectory: np.ndarray, n_regions: int, params_per_region: int) -> np.ndarray:
    """Phase 1: Var of each region's gradient components, summed over its P components; (M,)."""
    var = per_trajectory.var(axis=0, ddof=1)
    return var.reshape(n_regions, params_per_region).sum(axis=1)
