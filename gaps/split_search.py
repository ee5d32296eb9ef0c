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


def candidate_gradients(
    coordinate: np.ndarray, in_region: np.ndarray, phi: np.ndarray, thresholds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory left/right gradients for every threshold.

    coordinate (N, H): s_t[xi]; in_region (N, H) bool; phi (N, H, P): per-step terms of the
    region's parameter block (or any per-step terms to be summed the same way, e.g. phi stacked
    with its rounding scales); thresholds (K,). Returns left, right, each (K, N, P).
    """
    n, _, p = phi.shape
    traj, step = np.nonzero(in_region)  # row-major: grouped by trajectory
    x = coordinate[traj, step]
    order = np.lexsort((x, traj))
    traj, x, terms = traj[order], x[order], phi[traj[order], step[order]]
    q = len(x)
    counts = np.bincount(traj, minlength=n)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # Per-trajectory prefix sums in a padded (N, L+1, P) layout, so that each left sum is a
    # partial sum of that trajectory's own terms (rounding relative to the trajectory only).
    width = int(counts.max(initial=0))
    padded = np.zeros((n, width, p))
    padded[traj, np.arange(q) - start[traj]] = terms
    prefix = np.zeros((n, width + 1, p))
    np.cumsum(padded, axis=1, out=prefix[:, 1:])
    suffix = np.zeros((n, width + 1, p))
    suffix[:, :width] = np.cumsum(padded[:, ::-1], axis=1)[:, ::-1]
    # Rank of each step among all the region's values: s_t[xi] <= c iff rank <= #{x <= c}.
    x_sorted = np.sort(x)
    rank = np.searchsorted(x_sorted, x, side="right")
    key = traj * (q + 1) + rank  # increasing along the (trajectory, x) order
    n_below = np.searchsorted(x_sorted, thresholds, side="right")  # (K,)
    query = np.arange(n)[None, :] * (q + 1) + n_below[:, None]  # (K, N)
    n_left = np.searchsorted(key, query, side="right") - start[None, :]
    rows = np.arange(n)[None, :]
    return prefix[rows, n_left], suffix[rows, n_left]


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
    grad_left: np.ndarray  # (P,) mean left gradient of the chosen candidate (empty if none)
    grad_right: np.ndarray  # (P,)
    chosen_angles: np.ndarray  # (N,) angle of each trajectory for the chosen candidate (NaN: excluded)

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
) -> SplitSearchResult:
    """Phases 3-4 for given candidate states: gradients, split test (`settings.test`,
    `settings.correction`), selection by ||g_l|| + ||g_r|| among the valid ones (the paper's,
    for every test)."""
    thresholds = batch.states[candidate_steps[:, 0], candidate_steps[:, 1], axis]
    return evaluate_thresholds(batch, grad, region, params_per_region, axis, thresholds, settings, candidate_steps)


def evaluate_thresholds(
    batch: Batch,
    grad: GradientEstimate,
    region: int,
    params_per_region: int,
    axis: int,
    thresholds: np.ndarray,
    settings: SplitTestSettings,
    candidate_steps: np.ndarray | None = None,
) -> SplitSearchResult:
    """`evaluate_candidates` for arbitrary thresholds (e.g. a grid); candidate_steps -1 if not states."""
    if candidate_steps is None:
        candidate_steps = np.full((len(thresholds), 2), -1, dtype=np.int64)
    in_region = region_steps(batch, region)
    p = params_per_region
    block = slice(region * p, (region + 1) * p)
    terms = grad.step_terms[:, :, block]
    bounded = settings.zero_rule != "exact"
    if bounded:
        terms = np.concatenate([terms, grad.rounding_scale[:, :, block]], axis=-1)
    left, right = candidate_gradients(batch.states[:, :-1, axis], in_region, terms, thresholds)
    (left, scale_left), (right, scale_right) = (
        (x[..., :p], x[..., p:] if bounded else None) for x in (left, right))
    zero_left = zero_sides(left, scale_left, settings.zero_rule, batch.n, batch.horizon)
    zero_right = zero_sides(right, scale_right, settings.zero_rule, batch.n, batch.horizon)
    test, angles = split_test(left, right, zero_left, zero_right, settings)
    mean_left, mean_right = left.mean(axis=1), right.mean(axis=1)
    norm_left = np.linalg.norm(mean_left, axis=1)
    norm_right = np.linalg.norm(mean_right, axis=1)
    score = np.where(test.valid, norm_left + norm_right, -np.inf)
    chosen = int(np.argmax(score)) if test.valid.any() else -1
    empty = np.zeros(0)
    return SplitSearchResult(
        region=region,
        axis=axis,
        candidate_steps=candidate_steps,
        thresholds=thresholds,
        test=test,
        norm_left=norm_left,
        norm_right=norm_right,
        chosen=chosen,
        grad_left=mean_left[chosen] if chosen >= 0 else empty,
        grad_right=mean_right[chosen] if chosen >= 0 else empty,
        chosen_angles=angles[chosen] if chosen >= 0 else np.full(batch.n, np.nan),
    )


def region_variances(per_trajectory: np.ndarray, n_regions: int, params_per_region: int) -> np.ndarray:
    """Phase 1: Var of each region's gradient components, summed over its P components; (M,)."""
    var = per_trajectory.var(axis=0, ddof=1)
    return var.reshape(n_regions, params_per_region).sum(axis=1)
