"""Axis-aligned binary partition of the state space (the regions of Definition 1).

Stored as flat node arrays so that it can be copied, compared and recorded as arrays:

* ``axis[n]``      split axis of internal node n, -1 for a leaf;
* ``threshold[n]`` split value; a state goes LEFT when ``s[axis] <= threshold``;
* ``left[n]``, ``right[n]`` child node indices (-1 for a leaf);
* ``region[n]``    region index of leaf n (the row of the policy's parameter array), -1 inside.

Regions are therefore half-open boxes ``low < s <= high`` (with -inf / +inf at the edges).
Splitting region m keeps index m for the left child and appends the right child as region M,
so the parameter array grows by one row at the end and earlier rows keep their meaning.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


# Box membership costs states x regions x split axes comparisons; above this many, walk the tree.
_BOX_TEST_LIMIT = 1 << 16


@dataclass(frozen=True)
class _Lookup:
    axes: np.ndarray  # the axes that splits use
    cuts: np.ndarray | None  # one split axis: sorted interval upper ends (M - 1,) ...
    regions: np.ndarray | None  # ... and the region of each interval (M,)
    low: np.ndarray | None  # several axes: (1, M, len(axes)) region boxes on those axes
    high: np.ndarray | None


@dataclass(frozen=True)
class Partition:
    state_dim: int
    axis: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    region: np.ndarray

    @staticmethod
    def whole_space(state_dim: int) -> "Partition":
        """One region covering the whole state space."""
        return Partition(
            state_dim=state_dim,
            axis=np.array([-1], dtype=np.int64),
            threshold=np.array([np.nan]),
            left=np.array([-1], dtype=np.int64),
            right=np.array([-1], dtype=np.int64),
            region=np.array([0], dtype=np.int64),
        )

    def validate(self, max_state_dim: int = 100_000) -> None:
        """Raise ValueError unless the arrays form a binary tree whose leaves number the regions.

        Used on partitions read from files: a cycle or a dangling child would make `locate`
        and `boxes` loop or fail.
        """
        n = len(self.axis)
        if not 1 <= self.state_dim <= max_state_dim:
            raise ValueError(f"state_dim {self.state_dim} out of range")
        if n == 0 or any(len(a) != n for a in (self.threshold, self.left, self.right, self.region)):
            raise ValueError("node arrays of different lengths")
        leaf = self.axis < 0
        if (self.axis >= self.state_dim).any() or (self.axis[leaf] != -1).any():
            raise ValueError("split axis out of range")
        inner = ~leaf
        if (self.left[leaf] != -1).any() or (self.right[leaf] != -1).any() or (self.region[inner] != -1).any():
            raise ValueError("leaf/inner node fields inconsistent")
        if not np.isfinite(self.threshold[inner]).all():
            raise ValueError("non-finite threshold")
        children = np.concatenate([self.left[inner], self.right[inner]])
        if not np.array_equal(np.sort(children), np.arange(1, n)):
            raise ValueError("not a tree: every node but the root must be exactly one node's child")
        seen, frontier = 1, [0]  # each node has one parent; all reachable from the root = no cycle
        visited = np.zeros(n, dtype=bool)
        visited[0] = True
        while frontier:
            nxt = []
            for node in frontier:
                if not leaf[node]:
                    for c in (self.left[node], self.right[node]):
                        if visited[c]:
                            raise ValueError("not a tree: a node is reached twice")
                        visited[c] = True
                        nxt.append(int(c))
            seen += len(nxt)
            frontier = nxt
        if seen != n:
            raise ValueError("not a tree: some nodes are not reachable from the root")
        if not np.array_equal(np.sort(self.region[leaf]), np.arange(leaf.sum())):
            raise ValueError("leaf region indices are not 0..M-1")

    def __repr__(self) -> str:
        splits = [f"s[{a}] <= {t:.4g}" for a, t in zip(self.axis, self.threshold) if a >= 0]
        shown = ", ".join(splits[:6]) + (f", ... ({len(splits)} splits)" if len(splits) > 6 else "")
        return f"Partition({self.n_regions} region{'s' if self.n_regions != 1 else ''} of a {self.state_dim}-D state" + (f"; splits {shown})" if splits else ")")

    @property
    def n_regions(self) -> int:
        return int((self.region >= 0).sum())

    @property
    def n_nodes(self) -> int:
        return len(self.axis)

    def leaf_of_region(self, m: int) -> int:
        return int(np.flatnonzero(self.region == m)[0])

    def locate(self, states: np.ndarray) -> np.ndarray:
        """Region index of every state; states (..., dS) -> (...) int64.

        The result is that of walking each state down the tree (left when ``s[axis] <=
        threshold``), computed the cheapest exact way for the tree's shape: a partition whose
        splits all lie on one axis is a set of intervals, found by one `searchsorted`; a small
        tree tests box membership on the split axes; anything else (and any state no box
        holds: NaN, -inf) walks the tree.
        """
        flat = states.reshape(-1, self.state_dim)
        if self.n_nodes == 1:
            return np.zeros(states.shape[:-1], dtype=np.int64)
        lookup = self._lookup
        if lookup.cuts is not None:
            # NaN sorts last and goes right at every node: both end in the last interval.
            found = lookup.regions[lookup.cuts.searchsorted(flat[:, lookup.axes[0]], side="left")]
        elif len(flat) * lookup.low.size <= _BOX_TEST_LIMIT:
            x = flat[:, lookup.axes][:, None, :]
            inside = np.logical_and.reduce((lookup.low < x) & (x <= lookup.high), axis=2)
            found = inside.argmax(axis=1)
            held = np.logical_or.reduce(inside, axis=1)
            if not held.all():
                found[~held] = self._walk(flat[~held])
        else:
            found = self._walk(flat)
        return found.reshape(states.shape[:-1])

    def _walk(self, flat: np.ndarray) -> np.ndarray:
        """Walks all states down the tree together, one tree level per numpy step."""
        node = np.zeros(len(flat), dtype=np.int64)
        rows = np.arange(len(flat))
        inside = self.axis[node] >= 0
        while inside.any():
            ax = self.axis[node]
            value = flat[rows, np.maximum(ax, 0)]
            go_left = value <= self.threshold[node]
            child = np.where(go_left, self.left[node], self.right[node])
            node = np.where(inside, child, node)
            inside = self.axis[node] >= 0
        return self.region[node]

    @cached_property
    def _lookup(self) -> "_Lookup":
        """What `locate` needs, derived once from the (immutable) node arrays."""
        axes = np.unique(self.axis[self.axis >= 0])
        low, high = self.boxes()
        if len(axes) == 1:
            # Intervals (low, high] on one axis: the sorted upper ends are the cuts.
            order = np.argsort(high[:, axes[0]], kind="stable")
            return _Lookup(axes, high[order[:-1], axes[0]].copy(), order.astype(np.int64), None, None)
        return _Lookup(axes, None, None, low[None, :, axes].copy(), high[None, :, axes].copy())

    def split(self, region: int, axis: int, threshold: float) -> "Partition":
        """A new partition with `region` split at ``s[axis] <= threshold``."""
        if not 0 <= axis < self.state_dim:
            raise ValueError(f"axis {axis} outside 0..{self.state_dim - 1}")
        n = self.leaf_of_region(region)
        low, high = self.boxes()
        if not low[region, axis] < threshold < high[region, axis]:
            raise ValueError(f"threshold {threshold} not inside region {region} on axis {axis}")
        n_left, n_right = self.n_nodes, self.n_nodes + 1
        new_region = self.n_regions
        axis_a = np.append(self.axis, [-1, -1])
        axis_a[n] = axis
        thr = np.append(self.threshold, [np.nan, np.nan])
        thr[n] = threshold
        left = np.append(self.left, [-1, -1])
        left[n] = n_left
        right = np.append(self.right, [-1, -1])
        right[n] = n_right
        reg = np.append(self.region, [region, new_region])
        reg[n] = -1
        return Partition(self.state_dim, axis_a, thr, left, right, reg)

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each (M, dS): region m is ``low[m] < s <= high[m]``."""
        m = self.n_regions
        low = np.full((m, self.state_dim), -np.inf)
        high = np.full((m, self.state_dim), np.inf)
        # Depth-first walk over nodes (the tree is small; this is not on a per-sample path).
        stack = [(0, np.full(self.state_dim, -np.inf), np.full(self.state_dim, np.inf))]
        while stack:
            n, lo, hi = stack.pop()
            if self.axis[n] < 0:
                low[self.region[n]], high[self.region[n]] = lo, hi
                continue
            ax, c = self.axis[n], self.threshold[n]
            hi_left = hi.copy()
            hi_left[ax] = c
            lo_right = lo.copy()
            lo_right[ax] = c
            stack.append((self.left[n], lo, hi_left))
            stack.append((self.right[n], lo_right, hi))
        return low, high

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {
            "axis": self.axis,
            "threshold": self.threshold,
            "left": self.left,
            "right": self.right,
            "region": self.region,
        }

    def equals(self, other: "Partition") -> bool:
        return self.state_dim == other.state_dim and all(
            np.array_equal(a, b, equal_nan=True)
            for a, b in zip(self.as_arrays().values(), other.as_arrays().values())
        )
