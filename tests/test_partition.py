"""Checks of gaps.partition: locate against box membership, axes, numbering and validation."""

from __future__ import annotations

import numpy as np
import pytest

from gaps.partition import Partition


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([161803, *key]))


def _box_reference(part: Partition, states: np.ndarray) -> np.ndarray:
    """Region of each state from the boxes: low < s <= high on every axis, exactly one box."""
    low, high = part.boxes()
    inside = np.all((states[:, None, :] > low[None]) & (states[:, None, :] <= high[None]), axis=-1)
    assert np.all(inside.sum(axis=1) == 1), "boxes must tile the space"
    return inside.argmax(axis=1)


def _random_partition(rng: np.random.Generator, dim: int, n_splits: int) -> Partition:
    part = Partition.whole_space(dim)
    for _ in range(n_splits):
        m = int(rng.integers(part.n_regions))
        ax = int(rng.integers(dim))
        low, high = part.boxes()
        lo, hi = low[m, ax], high[m, ax]
        if np.isfinite(lo) and np.isfinite(hi):
            c = rng.uniform(lo, hi)
            if not lo < c < hi:
                continue
        elif np.isfinite(lo):
            c = lo + rng.exponential(1.0) + 1e-3
        elif np.isfinite(hi):
            c = hi - rng.exponential(1.0) - 1e-3
        else:
            c = rng.normal(0.0, 1.0)
        before = part.n_regions
        part = part.split(m, ax, c)
        assert part.n_regions == before + 1
    return part


def _locate_ignoring_axis(part: Partition, states: np.ndarray) -> np.ndarray:
    """The public research code's behaviour: compare s[0] with every threshold."""
    out = np.empty(len(states), dtype=np.int64)
    for i, s in enumerate(states):
        n = 0
        while part.axis[n] >= 0:
            n = part.left[n] if s[0] <= part.threshold[n] else part.right[n]
        out[i] = part.region[n]
    return out


@pytest.mark.parametrize("dim", [1, 2, 5])
@pytest.mark.parametrize("tree", range(4))
def test_locate_matches_box_membership(dim, tree):
    rng = _rng(1, dim, tree)
    n_splits = int(rng.integers(10, 31))
    part = _random_partition(rng, dim, n_splits)
    assert part.n_regions >= 8
    states = rng.normal(0.0, 1.5, (5000, dim))
    got = part.locate(states)
    assert got.dtype == np.int64 and got.shape == (5000,)
    np.testing.assert_array_equal(got, _box_reference(part, states))
    assert len(np.unique(got)) > 1


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_locate_ties_go_left(dim):
    rng = _rng(2, dim)
    part = _random_partition(rng, dim, 20)
    internal = np.flatnonzero(part.axis >= 0)
    states = rng.normal(0.0, 1.5, (len(internal) * 50, dim))
    for k, n in enumerate(internal):
        states[k * 50:(k + 1) * 50, part.axis[n]] = part.threshold[n]
    got = part.locate(states)
    np.testing.assert_array_equal(got, _box_reference(part, states))
    # A single split: the threshold itself is on the left side.
    p1 = Partition.whole_space(dim).split(0, dim - 1, 0.25)
    s = np.zeros((3, dim))
    s[:, dim - 1] = [0.25, np.nextafter(0.25, 1.0), np.nextafter(0.25, 0.0)]
    assert p1.locate(s).tolist() == [0, 1, 0]


def _walk_one_by_one(part: Partition, states: np.ndarray) -> np.ndarray:
    """The definition: each state walks the tree alone, left when s[axis] <= threshold."""
    out = np.empty(len(states), dtype=np.int64)
    for i, s in enumerate(states):
        n = 0
        while part.axis[n] >= 0:
            n = part.left[n] if s[part.axis[n]] <= part.threshold[n] else part.right[n]
        out[i] = part.region[n]
    return out


@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("one_axis", [False, True])
@pytest.mark.parametrize("n_states", [7, 3000])
def test_locate_is_the_tree_walk_for_every_shape_and_value(dim, one_axis, n_states):
    """locate's shortcuts (intervals on one axis, box membership, the walk for many states)
    agree with the walk, also on thresholds, NaN and infinities, which no box holds or which
    sort past every threshold."""
    rng = _rng(4, dim, one_axis, n_states)
    if one_axis:  # every split on one axis of a dim-dimensional space
        part = Partition.whole_space(dim)
        for c in rng.normal(0.0, 1.5, 12):
            part = part.split(int(part.locate(np.full((1, dim), c))[0]), dim - 1, float(c))
    else:
        part = _random_partition(rng, dim, 12)
    states = rng.normal(0.0, 1.5, (n_states, dim))
    special = np.concatenate([part.threshold[part.axis >= 0], [np.nan, np.inf, -np.inf, 0.0, -0.0]])
    where = rng.random(states.shape) < 0.3
    states[where] = rng.choice(special, int(where.sum()))
    got = part.locate(states)
    assert got.dtype == np.int64 and got.shape == (n_states,)
    np.testing.assert_array_equal(got, _walk_one_by_one(part, states))
    batched = states[: n_states // 7 * 7].reshape(7, -1, dim)
    np.testing.assert_array_equal(part.locate(batched).ravel(), got[: n_states // 7 * 7])


def test_axis_respected_in_2d():
    part = Partition.whole_space(2).split(0, 1, 0.0)  # region 0: s1 <= 0, region 1: s1 > 0
    states = np.array([[5.0, -1.0], [-5.0, 1.0], [5.0, 1.0], [-5.0, -1.0]])
    expected = [0, 1, 1, 0]
    assert part.locate(states).tolist() == expected
    # The axis-ignoring implementation gets this wrong (the test can tell them apart).
    assert _locate_ignoring_axis(part, states).tolist() != expected

    # First split on axis 0, then both halves on axis 1: the axis-0 side never changes.
    p = Partition.whole_space(2).split(0, 0, 0.0).split(0, 1, 2.0).split(1, 1, -2.0)
    rng = _rng(3)
    states = rng.uniform(-6, 6, (4000, 2))
    got = p.locate(states)
    left_side = states[:, 0] <= 0.0
    assert set(got[left_side]) == {0, 2}  # regions descended from the axis-0 left child
    assert set(got[~left_side]) == {1, 3}
    np.testing.assert_array_equal(got[left_side] == 2, states[left_side, 1] > 2.0)
    np.testing.assert_array_equal(got[~left_side] == 3, states[~left_side, 1] > -2.0)
    assert np.any(_locate_ignoring_axis(p, states) != got)


def test_split_validation():
    part = Partition.whole_space(2).split(0, 0, 1.0)  # region 0: s0 <= 1, region 1: s0 > 1
    for axis in (-1, 2, 5):
        with pytest.raises(ValueError):
            part.split(0, axis, 0.0)
    with pytest.raises(ValueError):
        part.split(0, 0, 1.0)  # on the boundary of region 0's box
    with pytest.raises(ValueError):
        part.split(0, 0, 3.0)  # outside region 0 (s0 <= 1)
    with pytest.raises(ValueError):
        part.split(1, 0, 0.5)  # outside region 1 (s0 > 1)
    with pytest.raises(ValueError):
        part.split(1, 0, np.nan)
    with pytest.raises(ValueError):
        part.split(1, 0, np.inf)
    # Valid splits still work and the original is not modified.
    before = part.as_arrays()
    part.split(1, 0, 2.0)
    part.split(0, 1, 100.0)
    for k, v in part.as_arrays().items():
        np.testing.assert_array_equal(v, before[k])


def test_region_numbering():
    p0 = Partition.whole_space(2)
    assert p0.n_regions == 1
    p1 = p0.split(0, 0, 0.0)
    assert p1.n_regions == 2
    p2 = p1.split(0, 1, 1.0)  # split region 0: left keeps 0, right becomes 2
    assert p2.n_regions == 3
    p3 = p2.split(1, 1, -1.0)  # split region 1: left keeps 1, right becomes 3
    assert p3.n_regions == 4
    states = np.array([[-1.0, 0.5], [-1.0, 1.5], [1.0, -1.5], [1.0, -0.5]])
    assert p3.locate(states).tolist() == [0, 2, 1, 3]
    low, high = p3.boxes()
    np.testing.assert_array_equal(low[2], [-np.inf, 1.0])
    np.testing.assert_array_equal(high[2], [0.0, np.inf])
    np.testing.assert_array_equal(low[3], [0.0, -1.0])
    np.testing.assert_array_equal(high[3], [np.inf, np.inf])
    # The boxes of earlier regions only shrink: old region m's states stay in m or the new one.
    rng = _rng(4)
    s = rng.normal(0, 2, (3000, 2))
    r2, r3 = p2.locate(s), p3.locate(s)
    changed = r2 != r3
    assert changed.any() and np.all(r2[changed] == 1) and np.all(r3[changed] == 3)


def test_equals():
    a = Partition.whole_space(2).split(0, 0, 0.0).split(1, 1, 0.5)
    b = Partition.whole_space(2).split(0, 0, 0.0).split(1, 1, 0.5)
    assert a.equals(b) and b.equals(a)  # NaN thresholds of leaves compare equal
    assert not a.equals(Partition.whole_space(2).split(0, 0, 0.0).split(1, 1, 0.6))
    assert not a.equals(Partition.whole_space(2).split(0, 0, 0.0).split(1, 0, 0.5))
    assert not a.equals(Partition.whole_space(2).split(0, 0, 0.0).split(0, 1, 0.5))
    assert not Partition.whole_space(2).equals(Partition.whole_space(3))
    assert Partition.whole_space(3).equals(Partition.whole_space(3))


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_whole_space_locates_everything_to_region_0(dim):
    p = Partition.whole_space(dim)
    states = _rng(5, dim).normal(0, 1e3, (500, dim))
    states[0] = np.inf
    states[1] = -np.inf
    got = p.locate(states)
    assert got.dtype == np.int64 and np.all(got == 0)
    assert p.locate(states.reshape(50, 10, dim)).shape == (50, 10)


def test_locate_on_batched_arrays():
    rng = _rng(6)
    part = _random_partition(rng, 2, 15)
    states = rng.normal(0, 1.5, (40, 11, 2))
    got = part.locate(states)
    assert got.shape == (40, 11)
    np.testing.assert_array_equal(got.ravel(), _box_reference(part, states.reshape(-1, 2)))
    # (N, H+1, dS) as in a rollout batch, and a single state.
    assert part.locate(states[:, :5]).shape == (40, 5)
    assert int(part.locate(states[3, 4])) == got[3, 4]
