"""Pooled split searches in records (issue 22): /split/search's pool, --record-batches searches keeping
every batch a search used, recheck, what-if with another window, calibrate, truth, diff, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import record_config, record_messages

import replay
from gaps.split_search import evaluate_candidates
from gaps.split_test import decide
from replay.calibrate import calibrate, null_valid_counts, search_gradients
from replay.cli import main
from replay.recheck import check_attempt, convergence_window
from replay.rounding import RoundingSummary
from replay.truth import truth

POOLED = dict(env="lqr1d", algo="gaps", iterations=90, optimizer="adam", step_size=0.01, split_test="inner-product",
              split_window=10, max_splits=5, expansion_retries=20, max_epoch_iterations=14, eval_episodes=50, seed=4)
BATCH_TOPICS = ("/iteration/batch", "/split/batch", "/run/started")


def _record(path: Path, config: dict, **options) -> Path:
    return record_config(config, path, **options)


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pooled")
    return {mode: _record(folder / f"{mode}.mcap", POOLED, record_batches=mode) for mode in ("all", "searches", "none")}


def test_searches_mode_keeps_exactly_the_batches_the_pooled_searches_used(records):
    with replay.open(records["all"]) as full, replay.open(records["searches"]) as kept:
        pooled = sorted({j for s in full.searches for j in range(s.iteration - len(s.result.pool.window_ess) + 1,
                                                                  s.iteration + 1)})
        own = sorted({s.iteration for s in full.searches})
        assert len(pooled) > 2 * len(own) > 0  # pools reach back: the test has something to keep
        held = [k for k in range(kept.n_iterations) if kept.batch(k) is not None]
        assert held == pooled
        assert [k for k in range(kept.n_iterations) if kept.iteration(k).batch is not None] == own
        for k in pooled:
            a, b = full.batch(k), kept.batch(k)
            for name in ("states", "actions", "rewards", "alive", "regions"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # every other message is the same in both records (same run, fewer samples kept; /run/started names the mode)
    a, b = record_messages(records["all"]), record_messages(records["searches"])
    assert {t: m for t, m in a.items() if t not in BATCH_TOPICS} == {t: m for t, m in b.items() if t not in BATCH_TOPICS}
    assert "/split/batch" not in a and len(b["/split/batch"]) == len(pooled) - len(own)
    assert "/split/batch" not in record_messages(records["none"])


@pytest.mark.parametrize("mode", ["all", "searches"])
def test_recheck_re_derives_pooled_searches_exactly(records, mode):
    with replay.open(records[mode]) as run:
        report = replay.recheck(run)
        assert report.ok, report.differences[:3]
        assert report.attempts == len({s.iteration for s in run.searches}) >= 4 and not report.unverifiable
        assert all(s.result.pool is not None and len(s.result.pool.iterations) > 1 for s in run.searches)


def test_recheck_without_samples_says_so(records):
    with replay.open(records["none"]) as run:
        report = replay.recheck(run)
        assert report.ok and report.unverifiable == sorted({s.iteration for s in run.searches})


def test_recheck_sees_a_wrong_pool(records):
    """The pool is part of what is compared: a search recorded with other pooled iterations (or weights)
    does not re-check."""
    with replay.open(records["all"]) as run:
        s = run.searches[0]
        k = s.iteration
        window = convergence_window(run, k, run.window_start(k))
        assert [w.iteration for w in window] == s.result.pool.iterations[:-1].tolist()
        fine, _, _ = check_attempt(run.started, run.recompute(k), [x for x in run.searches if x.iteration == k],
                                   next((x for x in run.splits if x.iteration == k), None), window)
        assert fine == []
        pool = replace(s.result.pool, log_weights=s.result.pool.log_weights + 1e-12)
        wrong = replace(s, result=replace(s.result, pool=pool))
        found, _, _ = check_attempt(run.started, run.recompute(k), [wrong], None, window)
        assert any("pool.log_weights" in f.path for f in found), found
        assert not RoundingSummary.of(found).within()  # far beyond rounding
        shorter, _, _ = check_attempt(run.started, run.recompute(k), [s], None, window[1:])
        assert any("pool.iterations" in f.path and f.kind == "decision" for f in shorter), shorter


def test_whatif_with_another_window(records):
    with replay.open(records["all"]) as run:
        s = run.searches[0]
        same = replay.whatif(run, 0)
        assert same.pooled_iterations == tuple(s.result.pool.iterations.tolist()) and same.flips.size == 0
        np.testing.assert_array_equal(same.result.test.inner_product, s.result.test.inner_product)
        one = replay.whatif(run, 0, window=1)
        assert one.pooled_iterations == () and one.result.pool is None
        redone = run.recompute(s.iteration)
        p = run.started.params_per_region
        single = evaluate_candidates(redone.iteration.batch, redone.grad, s.result.region, p, s.result.axis,
                                     s.result.candidate_steps, replace(s.settings, window=1))
        np.testing.assert_array_equal(one.result.test.p_adjusted, single.test.p_adjusted)
        assert one.result.test.valid.sum() < s.result.test.valid.sum()  # the pool has power the batch lacks
        five = replay.whatif(run, 0, window=5)
        assert five.pooled_iterations == tuple(range(s.iteration - 4, s.iteration + 1))
        wide = replay.whatif(run, 0, window=40).as_dict()
        assert "convergence window holds" in wide["window_note"]
    with replay.open(records["searches"]) as run:
        s = run.searches[0]
        start = run.window_start(s.iteration)
        if s.iteration - start + 1 > len(s.result.pool.iterations):  # (the window was longer than the pool)
            note = replay.whatif(run, 0, window=40).window_note
            assert "holds the batches of" in note
        with pytest.raises(ValueError):
            replay.whatif(run, 0, window=0)


def test_calibrate_pooled_searches(records):
    with replay.open(records["all"]) as run:
        c = calibrate(run, draws=64, seed=1)
        assert [x.observed_valid for x in c.searches] == [x.recorded_valid for x in c.searches]
        assert c.summary()["valid_rate"] > c.summary()["null_valid_rate"]
        s = run.searches[0]
        g = search_gradients(run, s)
        assert g.weights is not None and len(g.weights) == s.result.pool.trajectories
        np.testing.assert_allclose(np.log(g.weights), s.result.pool.log_weights, rtol=0, atol=1e-12)
        # the weighted sign-flip shortcuts give the counts of running the test on flipped gradients
        signs = np.random.default_rng(3).choice(np.array([-1.0, 1.0]), size=(30, g.left.shape[1]))
        for test in ("angles", "inner-product"):
            settings = replace(s.settings, test=test, alpha=0.3)
            fast = null_valid_counts(g, settings, "sign-flip", 30, np.random.default_rng(3))
            right = g.right[None] * signs[:, None, :, None]
            direct = decide(np.broadcast_to(g.left, right.shape), right, np.broadcast_to(g.zero_left, right.shape[:-1]),
                            np.broadcast_to(g.zero_right, right.shape[:-1]), settings, g.weights).sum(axis=-1)
            np.testing.assert_array_equal(fast, direct, err_msg=test)
        permuted = calibrate(run, null="permute", draws=8, seed=1)
        assert len(permuted.searches) == len(run.searches)
    with replay.open(records["none"]) as run:
        with pytest.raises(ValueError, match="no stored batch"):
            calibrate(run, draws=4)


def test_truth_on_a_pooled_search(records):
    with replay.open(records["searches"]) as run:
        t = truth(run, [0], episodes=3000)
        s = run.searches[0]
        assert t.searches[0].pooled_iterations == tuple(s.result.pool.iterations.tolist())
        assert [c.recorded_valid for c in t.searches[0].candidates] == s.result.test.valid.tolist()
        assert t.as_dict()["per_search"][0]["pooled_iterations"] == s.result.pool.iterations.tolist()


def test_diff_names_the_window(records, tmp_path):
    single = _record(tmp_path / "single.mcap", {**POOLED, "split_window": 1})
    d = replay.diff(single, records["all"])
    assert not d.identical and d.config_differences["split_window"] == [None, 10]


def _main(capsys, *args):
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli(records, capsys, tmp_path):
    code, out, _ = _main(capsys, "replay", "searches", str(records["all"]))
    assert code == 0 and "pooled" in out.splitlines()[0] and "ESS" in out.splitlines()[0]
    code, out, _ = _main(capsys, "replay", "whatif", str(records["all"]), "--search", "0", "--split-window", "1", "--json")
    d = json.loads(out)
    assert code == 0 and d["pooled_iterations"] == [] and d["split_window"] == 1 and d["recorded_pooled_iterations"]
    code, out, _ = _main(capsys, "replay", "whatif", str(records["all"]), "--search", "0", "--split-window", "5")
    assert code == 0 and "pooled batches:" in out
    code, out, err = _main(capsys, "replay", "calibrate", str(records["none"]), "--draws", "4")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "no stored batch" in err
    code, _, err = _main(capsys, "train", "--env", "lqr1d", "--split-window", "0", "--out", str(tmp_path / "x.mcap"))
    assert code == 2 and "split_window must be >= 1" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()
    code, out, _ = _main(capsys, "train", "--help")
    assert code == 0 and "--split-window" in out and "--split-ess-floor" in out
