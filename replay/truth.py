"""Ground truth for recorded split searches: the *expected* left and right gradients, by fresh rollouts.

For a recorded search at iteration k, the policy that acted at k is rolled out on `episodes`
(also for a pooled search, `--split-window`: its importance weights target that policy's
expected gradients, so the truth is the same)
fresh episodes (seed stream SeedSequence(seed, spawn_key=(k, 3, attempt)); stream 3 is
"truth", next to the run's 0 = rollouts, 1 = searches, 2 = evaluation), and for every recorded
candidate the per-trajectory left/right gradients are computed with the run's estimator and
baseline form (`gaps.gpomdp`, `gaps.split_search.candidate_gradients`). Episodes are processed
in chunks; each chunk's baseline is its own (bias O(1/chunk), negligible at 20,000), and only
sufficient statistics are kept, so memory does not grow with `episodes`. Per candidate:

* E g_l, E g_r (and E g_parent = their sum) with standard errors;
* theta = <E g_l, E g_r> by the unbiased U-statistic over all pairs of different episodes, with a
  95% interval from its first-order (Hoeffding) variance plus the degenerate term;
  *truly opposite* (eq. 38 on the mean gradients) when the interval lies below 0, *not* when
  above, *undetermined* otherwise; and the expected angle between E g_l and E g_r;
* the first-order improvement of splitting there, eta (|E g_l|^2 + |E g_r|^2 - |E g_parent|^2)
  = -2 eta theta for the recorded constant step eta; for Adam, the same with each component
  weighted by the recorded preconditioner 1 / (sqrt(v_hat) + eps) of the region before the
  update (momentum ignored).

The report compares with the recorded decisions: a confusion table over all candidates
(valid / not valid x truly opposite / not / undetermined), and for every search that chose a
candidate, the rank of the chosen candidate's true improvement among its K candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaps.envs import make_env
from gaps.gpomdp import estimate_gradient
from gaps.rollout import rollout
from gaps.split_search import candidate_gradients, region_steps
from gaps.split_test import angles_between

from .run import Run

TRUTH_STREAM = 3
MAX_EPISODES = 100_000_000
CHUNK_ELEMENTS = 2_000_000  # candidates x episodes x P per chunk (~16 MB per side)
Z95 = 1.959963984540054


def truth_key(iteration: int, attempt: int) -> tuple[int, int, int]:
    return (iteration, TRUTH_STREAM, attempt)


@dataclass
class CandidateTruth:
    threshold: float
    recorded_valid: bool
    mean_left: np.ndarray  # (P,)
    se_left: np.ndarray
    mean_right: np.ndarray
    se_right: np.ndarray
    inner_product: float  # theta = <E g_l, E g_r>
    inner_product_ci: tuple[float, float]
    expected_angle: float  # angle between E g_l and E g_r, in [0, pi]
    improvement: float  # first-order improvement of splitting here (recorded optimizer)
    improvement_ci: tuple[float, float]

    @property
    def opposite(self) -> str:
        low, high = self.inner_product_ci
        return "yes" if high < 0 else ("no" if low > 0 else "undetermined")

    def as_dict(self) -> dict:
        return {
            "threshold": self.threshold, "recorded_valid": self.recorded_valid,
            "mean_left": self.mean_left.tolist(), "se_left": self.se_left.tolist(),
            "mean_right": self.mean_right.tolist(), "se_right": self.se_right.tolist(),
            "mean_parent": (self.mean_left + self.mean_right).tolist(),
            "inner_product": self.inner_product, "inner_product_ci95": list(self.inner_product_ci),
            "truly_opposite": self.opposite, "expected_angle": self.expected_angle,
            "improvement": self.improvement, "improvement_ci95": list(self.improvement_ci),
        }


@dataclass
class SearchTruth:
    index: int
    iteration: int
    attempt: int
    region: int
    axis: int
    episodes: int
    seed: int
    seed_spawn_key: tuple[int, ...]
    step: str  # how the improvement was computed
    chosen: int  # the recorded choice (-1: none)
    candidates: list[CandidateTruth]
    pooled_iterations: tuple[int, ...] = ()  # a pooled search: the batches it ran on (truth: the policy at k)

    @property
    def chosen_rank(self) -> int | None:
        """1 = the chosen candidate has the largest true improvement of the search."""
        if self.chosen < 0:
            return None
        imp = np.array([c.improvement for c in self.candidates])
        return int(1 + (imp > imp[self.chosen]).sum())

    @property
    def chosen_indistinguishable_from_best(self) -> bool | None:
        """The chosen candidate's improvement interval reaches the best point estimate."""
        if self.chosen < 0:
            return None
        best = max(c.improvement for c in self.candidates)
        return bool(self.candidates[self.chosen].improvement_ci[1] >= best)

    def as_dict(self) -> dict:
        imp = [c.improvement for c in self.candidates]
        return {
            "search": self.index, "iteration": self.iteration, "attempt": self.attempt, "region": self.region,
            "axis": self.axis, "episodes": self.episodes, "seed": self.seed, "seed_spawn_key": list(self.seed_spawn_key),
            "pooled_iterations": list(self.pooled_iterations),
            "improvement_step": self.step, "chosen": self.chosen, "chosen_rank": self.chosen_rank,
            "chosen_indistinguishable_from_best": self.chosen_indistinguishable_from_best,
            "best_improvement": max(imp) if imp else None,
            "chosen_improvement": imp[self.chosen] if self.chosen >= 0 else None,
            "candidates": [c.as_dict() for c in self.candidates],
        }


@dataclass
class TruthReport:
    path: str
    searches: list[SearchTruth]

    def confusion(self) -> dict:
        table = {v: {o: 0 for o in ("yes", "no", "undetermined")} for v in ("valid", "invalid")}
        for s in self.searches:
            for c in s.candidates:
                table["valid" if c.recorded_valid else "invalid"][c.opposite] += 1
        return table

    def summary(self) -> dict:
        t = self.confusion()
        opposite = t["valid"]["yes"] + t["invalid"]["yes"]
        not_opposite = t["valid"]["no"] + t["invalid"]["no"]
        chosen = [s for s in self.searches if s.chosen >= 0]
        return {
            "path": self.path, "searches": len(self.searches),
            "candidates": sum(len(s.candidates) for s in self.searches),
            "confusion": t,
            "power": t["valid"]["yes"] / opposite if opposite else None,  # P(valid | truly opposite)
            "false_valid_rate": t["valid"]["no"] / not_opposite if not_opposite else None,  # P(valid | not)
            "chosen": len(chosen),
            "chosen_rank": [s.chosen_rank for s in chosen],
            "chosen_best": sum(s.chosen_rank == 1 for s in chosen),
            "chosen_indistinguishable_from_best": sum(bool(s.chosen_indistinguishable_from_best) for s in chosen),
            "chosen_truly_opposite": sum(s.candidates[s.chosen].opposite == "yes" for s in chosen),
        }

    def as_dict(self) -> dict:
        return {**self.summary(), "per_search": [s.as_dict() for s in self.searches]}


def _preconditioner(run: Run, k: int, region: int, p: int) -> tuple[np.ndarray, str]:
    """Per-component weights of the first-order improvement and what they are."""
    c = run.config
    eta = run.iteration(k).step_size
    if c.optimizer != "adam" or k == 0:
        return np.full(p, eta), f"constant step {eta:g}"
    state = run.iteration(k - 1).optimizer_state  # the state the update at k starts from
    t = int(state["t"])
    v_hat = state["v"][region * p:(region + 1) * p] / (1 - c.adam_beta2**t)
    return eta / (np.sqrt(v_hat) + c.adam_eps), f"Adam lr {eta:g} / (sqrt(v_hat) + eps) of the region at step {t}"


def search_truth(run: Run, index: int, episodes: int = 100_000, seed: int | None = None) -> SearchTruth:
    """Ground truth for recorded search `index` (record order)."""
    searches = run.searches
    if not 0 <= index < len(searches):
        raise IndexError(f"search {index} is outside 0..{len(searches) - 1} ({len(searches)} searches recorded)")
    if not 2 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 2..{MAX_EPISODES}; got {episodes}")
    s = searches[index]
    c = run.config
    seed = c.seed if seed is None else seed
    if seed < 0:
        raise ValueError(f"seed must be >= 0; got {seed}")
    k, r = s.iteration, s.result
    p = run.started.params_per_region
    block = slice(r.region * p, (r.region + 1) * p)
    policy = run.policy_at(iteration=k)
    env = make_env(c.env, threads=c.threads)
    key = truth_key(k, s.attempt)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))
    kk = len(r.thresholds)
    sums = {name: np.zeros(shape) for name, shape in (
        ("l", (kk, p)), ("r", (kk, p)), ("lr_diag", (kk, p)),
        ("ll", (kk, p, p)), ("rr", (kk, p, p)), ("lr", (kk, p, p)))}
    per_episode = max(kk * p, c.horizon * policy.n_params)  # candidate sums, or the batch's per-step arrays
    chunk = int(min(episodes, max(100, CHUNK_ELEMENTS // max(per_episode, 1))))
    for start in range(0, episodes, chunk):
        n = min(chunk, episodes - start)
        batch = rollout(env, policy, n, c.horizon, rng)
        scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
        grad = estimate_gradient(scores, batch.rewards, batch.alive, c.gamma, c.estimator, c.baseline,
                                 run.started.split_test.baseline_form)
        left, right = candidate_gradients(batch.states[:, :-1, r.axis], region_steps(batch, r.region),
                                          grad.step_terms[:, :, block], r.thresholds)
        sums["l"] += left.sum(axis=1)
        sums["r"] += right.sum(axis=1)
        sums["lr_diag"] += (left * right).sum(axis=1)
        sums["ll"] += np.einsum("knp,knq->kpq", left, left)
        sums["rr"] += np.einsum("knp,knq->kpq", right, right)
        sums["lr"] += np.einsum("knp,knq->kpq", left, right)
    weights, step = _preconditioner(run, k, r.region, p)
    ones = np.ones(p)
    theta, theta_se = _weighted_u(sums, episodes, ones)
    imp, imp_se = _weighted_u(sums, episodes, weights)
    n = episodes
    mean_l, mean_r = sums["l"] / n, sums["r"] / n
    var_l = (np.einsum("kpp->kp", sums["ll"]) - n * mean_l**2) / (n - 1)
    var_r = (np.einsum("kpp->kp", sums["rr"]) - n * mean_r**2) / (n - 1)
    angle = angles_between(mean_l[None], mean_r[None])[0]
    candidates = [
        CandidateTruth(
            float(r.thresholds[j]), bool(r.test.valid[j]), mean_l[j], np.sqrt(np.maximum(var_l[j], 0) / n), mean_r[j],
            np.sqrt(np.maximum(var_r[j], 0) / n), float(theta[j]),
            (float(theta[j] - Z95 * theta_se[j]), float(theta[j] + Z95 * theta_se[j])), float(angle[j]),
            float(-2 * imp[j]), (float(-2 * (imp[j] + Z95 * imp_se[j])), float(-2 * (imp[j] - Z95 * imp_se[j]))),
        )
        for j in range(kk)
    ]
    pooled = () if r.pool is None else tuple(int(j) for j in r.pool.iterations)
    return SearchTruth(index, k, s.attempt, r.region, r.axis, episodes, seed, key, step, r.chosen, candidates, pooled)


def _weighted_u(sums: dict, n: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """U_w = sum_{i != j} g_l_i' W g_r_j / (n (n - 1)) (W = diag w) and its standard error.

    Var U_w ~ Var(psi) / n + tr(W M_l W M_r) / n^2, with the influence psi = g_l' W mu_r +
    mu_l' W g_r and the second moments M; the second term covers the degenerate case mu = 0.
    """
    sl, sr = sums["l"], sums["r"]
    u = ((sl * sr * w).sum(axis=1) - (sums["lr_diag"] * w).sum(axis=1)) / (n * (n - 1.0))
    ml, mr = sl / n, sr / n
    cov = {name: sums[name] / n - np.einsum("kp,kq->kpq", a, b) * 1.0
           for name, a, b in (("ll", ml, ml), ("rr", mr, mr), ("lr", ml, mr))}
    a, b = w * mr, w * ml  # psi = g_l . a + b . g_r
    var_psi = (np.einsum("kp,kpq,kq->k", a, cov["ll"], a) + np.einsum("kp,kpq,kq->k", b, cov["rr"], b)
               + 2 * np.einsum("kp,kpq,kq->k", a, cov["lr"], b))
    ww = w[:, None] * w[None, :]
    degenerate = np.einsum("kpq,kqp->k", sums["ll"] / n * ww, sums["rr"] / n)
    return u, np.sqrt(np.maximum(var_psi, 0.0) / n + np.maximum(degenerate, 0.0) / n**2)


def truth(run: Run, indices: list[int] | None = None, episodes: int = 100_000, seed: int | None = None) -> TruthReport:
    """Ground truth for the given searches (default: every recorded search)."""
    n = len(run.searches)
    indices = list(range(n)) if indices is None else indices
    return TruthReport(str(run.path), [search_truth(run, i, episodes, seed) for i in indices])
