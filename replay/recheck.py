"""Re-check every recorded split decision from the stored samples (Lemma 3.1).

For each iteration with split searches, the gradient is recomputed from the stored batch
with the same `gaps` code, the expansion procedure itself (`gaps.train.expand`) is run again
on it — same region ranking, same axis order, same candidate draws (the run's seed and the
iteration's search stream) — and every statistic of every search, the decision and the
post-split gradient are compared with the record. Expected: exact equality. The timing of the
attempts is re-derived too: the convergence statistic of every iteration is recomputed from
the recorded gradients, and attempts must happen exactly where the run's rules call for one.
Lemma 3.1 (left + right = parent, per trajectory) is checked for every candidate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass

import numpy as np

from gaps.convergence import ConvergenceTest
from gaps.events import ListRecorder, SplitSearched
from gaps.gpomdp import estimate_gradient
from gaps.split_search import candidate_gradients, region_steps
from gaps.train import expand

from .run import Run


@dataclass
class Difference:
    iteration: int
    what: str
    detail: str

    def as_dict(self) -> dict:
        return {"iteration": self.iteration, "what": self.what, "detail": self.detail}


@dataclass
class RecheckReport:
    path: str
    searches: int = 0
    attempts: int = 0
    expansions: int = 0
    lemma_max_relative_error: float = 0.0
    differences: list[Difference] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.differences

    def as_dict(self) -> dict:
        return {
            "path": self.path, "ok": self.ok, "searches": self.searches, "attempts": self.attempts,
            "expansions": self.expansions, "lemma_max_relative_error": self.lemma_max_relative_error,
            "differences": [d.as_dict() for d in self.differences],
        }


LEMMA_TOLERANCE = 1e-10


def _compare(a, b, path: str, out: list[str]) -> None:
    """Append a description of every difference between recorded `a` and recomputed `b`."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            out.append(f"{path}: shape {a.shape} recorded, {b.shape} recomputed")
        elif not np.array_equal(a, b, equal_nan=a.dtype.kind == "f" and b.dtype.kind == "f"):
            if a.dtype.kind in "fiu" and b.dtype.kind in "fiu":
                diff = np.abs(a.astype(float) - b.astype(float))
                out.append(f"{path}: differs, max |difference| {np.nanmax(diff):.3g} at {int((diff > 0).sum())} entries")
            else:
                out.append(f"{path}: differs at {int((a != b).sum())} entries")
    elif is_dataclass(a):
        for f in fields(a):
            _compare(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}", out)
    elif isinstance(a, float) and isinstance(b, float):
        if not (a == b or (np.isnan(a) and np.isnan(b))):
            out.append(f"{path}: {a!r} recorded, {b!r} recomputed (difference {abs(a - b):.3g})")
    elif a != b:
        out.append(f"{path}: {a!r} recorded, {b!r} recomputed")


def _attempt_iterations(run: Run, report: RecheckReport) -> set[int]:
    """Recompute the convergence statistic of every iteration; return where attempts were due."""
    c = run.config
    if c.algo != "gaps":
        return set()
    searched = {s.iteration: s for s in run.searches()}
    split_at = set(run.expansions)
    test = ConvergenceTest(c.convergence_window, c.convergence_threshold)
    expanding = c.max_splits is None or c.max_splits > 0
    since, failures, n_splits, due_at = 0, 0, 0, set()
    for k in range(run.n_iterations):
        it = run.iteration(k)
        stat = test.update(it.grad_mean, it.grad_per_trajectory)
        if not (stat == it.convergence_statistic or (np.isnan(stat) and np.isnan(it.convergence_statistic))):
            report.differences.append(Difference(k, "convergence statistic", f"{it.convergence_statistic!r} recorded, {stat!r} recomputed"))
        due = test.converged() or (c.max_epoch_iterations is not None and k - since + 1 >= c.max_epoch_iterations)
        if not (expanding and due):
            continue
        due_at.add(k)
        if k in split_at:
            n_splits, since = n_splits + 1, k + 1
            test.reset()
            if c.max_splits is not None and n_splits >= c.max_splits:
                expanding = False
        elif k in searched:
            failures, since = failures + 1, k + 1
            test.reset()
            if failures > c.expansion_retries:
                expanding = False
        else:
            break  # the record has no attempt where one was due: reported by the caller
    return due_at


def recheck(run: Run) -> RecheckReport:
    """Re-run every recorded expansion attempt on its stored batch and compare."""
    report = RecheckReport(str(run.path))
    c = run.config
    searches = run.searches()
    report.searches = len(searches)
    by_iteration: dict[int, list[SplitSearched]] = {}
    for s in searches:
        by_iteration.setdefault(s.iteration, []).append(s)
    splits = {s.iteration: s for s in run.splits}
    due = _attempt_iterations(run, report)
    for k in sorted(set(by_iteration) ^ due):
        what = "attempt without a due convergence test" if k in by_iteration else "no attempt where one was due"
        report.differences.append(Difference(k, "attempt timing", what))
    p = run.started.params_per_region
    for k, recorded in sorted(by_iteration.items()):
        report.attempts += 1
        it = run.iteration(k)
        batch = it.batch
        policy = run.policy_at(iteration=k)
        regions = policy.partition.locate(batch.states[:, :-1])
        if not np.array_equal(regions[batch.alive], batch.regions[batch.alive]):
            report.differences.append(Difference(k, "regions", "stored region indices differ from the partition's"))
        scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
        grad = estimate_gradient(scores, batch.rewards, batch.alive, c.gamma, c.estimator, c.baseline)
        found: list[str] = []
        for name in ("mean", "per_trajectory", "baseline"):
            _compare(getattr(it, "grad_" + name if name != "baseline" else name), getattr(grad, name), f"gradient.{name}", found)
        live = ListRecorder()
        split = expand(policy, batch, grad, c, recorded[0].settings, it.epoch, k, p, live)
        redone = live.of(SplitSearched)
        if len(redone) != len(recorded):
            found.append(f"{len(recorded)} searches recorded, {len(redone)} recomputed")
        for a, b in zip(recorded, redone):
            _compare(a, b, f"search {a.attempt}", found)
        recorded_split = splits.get(k)
        if (split is None) != (recorded_split is None):
            found.append(f"decision: {'a split' if recorded_split else 'no split'} recorded, "
                         f"{'a split' if split else 'no split'} recomputed")
        elif split is not None:
            result, post_grad, new_policy = split
            for name, a, b in (("region", recorded_split.region, result.region), ("axis", recorded_split.axis, result.axis),
                               ("threshold", recorded_split.threshold, result.threshold)):
                _compare(a, b, f"split.{name}", found)
            _compare(it.grad_applied, post_grad, "post-split gradient", found)
            if not recorded_split.partition.equals(new_policy.partition):
                found.append("partition after the split differs")
            report.expansions += 1
        for s in recorded:  # Lemma 3.1 on the stored samples, every candidate
            r = s.result
            if len(r.thresholds) == 0:
                continue
            block = slice(r.region * p, (r.region + 1) * p)
            left, right = candidate_gradients(batch.states[:, :-1, r.axis], region_steps(batch, r.region),
                                              grad.step_terms[:, :, block], r.thresholds)
            parent = grad.per_trajectory[:, block]
            scale = max(np.abs(parent).max(), np.abs(left).max(), 1e-300)
            err = float(np.abs(left + right - parent[None]).max() / scale)
            report.lemma_max_relative_error = max(report.lemma_max_relative_error, err)
            if err > LEMMA_TOLERANCE:
                found.append(f"Lemma 3.1: left + right differs from the parent by {err:.3g} (relative), search {s.attempt}")
        report.differences.extend(Difference(k, "split search", f) for f in found)
    return report
