"""Decisions compared exactly, computed values in ulps: how `recheck` and `diff` tell rounding
from a changed result.

A *decision* is what a run chose: which candidates are valid, the chosen candidate and its
threshold, found or not, the partition, the region and axis searched, the policy parameters,
counts and settings -- every integer, boolean and string, and the float fields in
`DECISION_FIELDS`. A *value* is any other float the run computed (gradients, statistics,
p-values, norms): on another platform it may differ in the last bits (docs/reproducibility.md).
A value's difference is measured in ulps: |a - b| / ulp(m), where m is the largest magnitude of
the field (all its entries, in both versions) and ulp(m) the gap between m and the next float64
(`numpy.spacing`); NaN equals NaN, NaN against a number is a decision (what is undefined
differs).

`ULP_BOUND` is the documented bound within which values count as equal up to rounding.
Differences compound through arithmetic (a p-value computed from a sum of a hundred
gradients that each moved by an ulp moves by more), so the bound is far above one ulp but far
below any difference a changed computation makes (measured in docs/reproducibility.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass

import numpy as np

ULP_BOUND = 4096.0  # 2^12 ulps: a relative difference of about 9e-13

# Float fields that are decisions (the rest of the floats are computed values).
DECISION_FIELDS = frozenset({
    "threshold", "thresholds",  # the chosen split point and the sampled candidate states (copied data)
    "params_before", "params_after", "params_replicated", "optimizer_state", "initial_params", "final_params",
    "theta", "step_size", "low", "high", "alpha",
})


def leaf(path: str) -> str:
    """The field name at the end of a path like 'search 0.result.test.rayleigh_p[3]'."""
    name = path.rsplit(".", 1)[-1].split("[", 1)[0]
    return name.strip()


def is_decision_field(path: str) -> bool:
    """A field of DECISION_FIELDS or inside one (update.optimizer_state.m: Adam's moments)."""
    return any(part.split("[", 1)[0].strip() in DECISION_FIELDS for part in path.split("."))


def _precision(a: np.ndarray, b: np.ndarray) -> np.dtype:
    """The float type whose last bit a difference is counted in: the less precise of the two
    fields' (a float32 record's states are counted in float32 ulps); float64 for other types."""
    kinds = [x.dtype for x in (a, b) if x.dtype.kind == "f"]
    return min(kinds, key=lambda d: np.finfo(d).precision) if kinds else np.dtype(np.float64)


def ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise distance in ulps of the field's largest magnitude (over all entries of both;
    for a scalar, its own), in the field's own precision (float32 fields in float32 ulps): 0 where
    equal (NaN = NaN, +0 = -0), inf where one is NaN or infinite and the other not. The field's
    scale, not each entry's, because entries that are sums cancelling to near zero (a
    per-trajectory gradient, an inner product) carry the rounding of their terms."""
    a, b = np.asarray(a), np.asarray(b)
    precision = _precision(a, b)
    a, b = a.astype(np.float64), b.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.concatenate([np.abs(a[np.isfinite(a)]).ravel(), np.abs(b[np.isfinite(b)]).ravel()])
        m = finite.max(initial=0.0)
        scale = float(np.spacing(precision.type(m)))
        if not math.isfinite(scale):  # m beyond the less precise type's range (a float32 vs float64 field)
            scale = float(np.spacing(m))
        out = np.abs(a - b) / scale
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    out = np.where(same, 0.0, out)
    return np.where(np.isfinite(out), out, np.inf)


def _bitwise_same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Entries equal as recorded: the same number with the same sign (+0 is not -0), or both NaN."""
    return ((a == b) & (np.signbit(a) == np.signbit(b))) | (np.isnan(a) & np.isnan(b))


@dataclass
class Discrepancy:
    """One field that differs between two versions of a record (recorded vs recomputed, or A vs B)."""

    iteration: int
    what: str  # the message or step ("split search", "iteration", a topic)
    path: str  # the field, e.g. "search 0.result.test.rayleigh_p"
    kind: str  # "decision" or "value"
    detail: str  # e.g. "0.713 vs 0.713001"
    ulps: float = math.inf  # the largest distance of its entries (values); inf for decisions
    abs_difference: float = math.nan
    entries: int = 1

    def as_dict(self) -> dict:
        return {"iteration": self.iteration, "what": self.what, "field": self.path, "kind": self.kind,
                "detail": self.detail, "ulps": None if math.isinf(self.ulps) else self.ulps,
                "abs_difference": None if math.isnan(self.abs_difference) else self.abs_difference,
                "entries": self.entries}

    def line(self) -> str:
        size = ""
        if self.kind == "value" and math.isfinite(self.ulps):
            size = f" (|Δ| {self.abs_difference:.3g}, {ulps_text(self.ulps)}"
            size += f", {self.entries} entries)" if self.entries > 1 else ")"
        return f"iteration {self.iteration}: {self.what}: {self.path}: {self.detail}{size}"


def ulps_text(u: float) -> str:
    return f"{u:.0f} ulps" if u >= 10 else f"{u:.3g} ulp{'s' if u != 1 else ''}"


def _fmt(x) -> str:
    if isinstance(x, float) or isinstance(x, np.floating):
        return repr(float(x))
    return repr(x)


def compare_values(a, b, path: str, iteration: int, what: str, out: list[Discrepancy],
                   kind: str | None = None) -> None:
    """Append a Discrepancy for every way `b` differs from `a` (arrays, dicts, dataclasses,
    scalars, walked field by field). `kind` forces decision or value; by default integers,
    booleans, strings and `DECISION_FIELDS` are decisions, other floats values. A None on the
    `a` side is a field the older record did not have: not compared."""
    if a is None and b is not None:
        return
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            out.append(Discrepancy(iteration, what, path, "decision", f"shape {a.shape} vs {b.shape}"))
            return
        floats = a.dtype.kind == "f" and b.dtype.kind == "f"
        if floats:
            differ = ~_bitwise_same(a, b)
            if not differ.any():
                return
        elif np.array_equal(a, b):
            return
        if not floats or (kind or ("decision" if is_decision_field(path) else "value")) == "decision":
            differ = differ if floats else (a != b)
            idx = np.argwhere(differ)
            first = tuple(int(i) for i in idx[0]) if idx.size else ()
            at = f"[{', '.join(map(str, first))}]" if first else ""
            out.append(Discrepancy(iteration, what, path, "decision",
                                   f"differs at {int(differ.sum())} of {a.size} entries; first {path.rsplit('.', 1)[-1]}{at}: "
                                   f"{_fmt(a[first] if first else a)} vs {_fmt(b[first] if first else b)}",
                                   entries=int(differ.sum())))
            return
        u = ulps(a, b)
        nan_mismatch = np.isnan(a) != np.isnan(b)
        if nan_mismatch.any():
            i = tuple(int(v) for v in np.argwhere(nan_mismatch)[0])
            out.append(Discrepancy(iteration, what, path, "decision",
                                   f"defined in one, NaN in the other at {int(nan_mismatch.sum())} entries; first "
                                   f"[{', '.join(map(str, i))}]: {_fmt(a[i])} vs {_fmt(b[i])}", entries=int(nan_mismatch.sum())))
            return
        # the largest distance; where every distance is 0 (only the sign of a zero differs), the first such entry
        flat = int(np.argmax(u)) if u.max() > 0 else int(np.argmax(differ.ravel()))
        worst = np.unravel_index(flat, u.shape) if u.ndim else ()
        at = f"[{', '.join(str(int(i)) for i in worst)}]" if u.ndim else ""
        with np.errstate(invalid="ignore", over="ignore"):
            diff = np.abs(a.astype(float) - b.astype(float))
        out.append(Discrepancy(iteration, what, path + at if u.ndim else path, "value",
                               f"{_fmt(a[worst])} vs {_fmt(b[worst])}", float(u[worst]),
                               float(np.nanmax(diff)) if np.isfinite(diff).any() else math.inf, int(differ.sum())))
    elif isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            out.append(Discrepancy(iteration, what, path, "decision", f"keys {sorted(a)} vs {sorted(b)}"))
        for key in sorted(set(a) & set(b), key=str):
            compare_values(a[key], b[key], f"{path}.{key}", iteration, what, out, kind)
    elif is_dataclass(a) and is_dataclass(b) and type(a) is type(b):
        for f in fields(a):
            compare_values(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}", iteration, what, out, kind)
    elif isinstance(a, float) and isinstance(b, float):
        if (a == b and math.copysign(1.0, a) == math.copysign(1.0, b)) or (math.isnan(a) and math.isnan(b)):
            return
        k = kind or ("decision" if is_decision_field(path) else "value")
        if k == "decision" or math.isnan(a) or math.isnan(b):
            out.append(Discrepancy(iteration, what, path, "decision", f"{_fmt(a)} vs {_fmt(b)}"))
        else:
            out.append(Discrepancy(iteration, what, path, "value", f"{_fmt(a)} vs {_fmt(b)}",
                                   float(ulps(np.float64(a), np.float64(b))), abs(a - b)))
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b) and \
            any(isinstance(x, (np.ndarray, float, dict)) or is_dataclass(x) for x in a):
        for i, (x, y) in enumerate(zip(a, b)):
            compare_values(x, y, f"{path}[{i}]", iteration, what, out, kind)
    elif a != b:
        out.append(Discrepancy(iteration, what, path, "decision", f"{_fmt(a)} vs {_fmt(b)}"))


@dataclass
class RoundingSummary:
    """All discrepancies of a comparison, told apart. The lists may hold only the first of many
    (`diff` keeps a bounded number per kind, and the worst value); the counts are of all."""

    decisions: list[Discrepancy] = field(default_factory=list)
    values: list[Discrepancy] = field(default_factory=list)
    decision_count: int = 0  # how many differ in all (at least the listed ones)
    value_count: int = 0

    @classmethod
    def of(cls, discrepancies: list[Discrepancy]) -> "RoundingSummary":
        return cls([d for d in discrepancies if d.kind == "decision"], [d for d in discrepancies if d.kind == "value"])

    @property
    def n_decisions(self) -> int:
        return max(self.decision_count, len(self.decisions))

    @property
    def n_values(self) -> int:
        return max(self.value_count, len(self.values))

    @property
    def max_ulps(self) -> float:
        return max((d.ulps for d in self.values), default=0.0)

    @property
    def worst(self) -> Discrepancy | None:
        return max(self.values, key=lambda d: d.ulps, default=None)

    def within(self, bound: float = ULP_BOUND) -> bool:
        return not self.decisions and self.max_ulps <= bound

    def sentence(self, bound: float = ULP_BOUND) -> str:
        """e.g. 'decisions: identical; values: within 3 ulps (max at iteration 20, search 0...rayleigh_p)'."""
        decisions = "identical" if not self.decisions else f"{self.n_decisions} differ (first: {self.decisions[0].line()})"
        worst = self.worst
        if worst is None:
            values = "identical"
        else:
            verdict = "within" if worst.ulps <= bound else f"beyond the bound of {bound:.0f} ulps:"
            n = self.n_values
            values = (f"{verdict} {ulps_text(worst.ulps)} (max at iteration {worst.iteration}, {worst.path}; "
                      f"{n} field{'s differ' if n != 1 else ' differs'})")
        return f"decisions: {decisions}; values: {values}"

    def as_dict(self, bound: float = ULP_BOUND) -> dict:
        worst = self.worst
        return {"decisions_identical": not self.decisions, "values_identical": not self.values,
                "max_ulps": self.max_ulps, "ulp_bound": bound, "within_bound": self.within(bound),
                "max_at": None if worst is None else {"iteration": worst.iteration, "field": worst.path},
                "decisions_differing": self.n_decisions, "values_differing": self.n_values,
                "differences_listed": len(self.decisions) + len(self.values),
                "decision_differences": [d.as_dict() for d in self.decisions],
                "value_differences": [d.as_dict() for d in self.values]}
