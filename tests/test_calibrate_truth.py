"""Issue 11, parts 2 and 3: `gaps replay calibrate` (null from the stored samples) and
`gaps replay truth` (expected gradients by fresh rollouts).

* calibrate's null is exact under a seed, its shortcuts equal the direct evaluation, it gives a
  valid rate <= alpha on synthetic batches where H0 holds, and it sees real structure where H1
  holds; on a record it reproduces the recorded counts;
* truth agrees with the exact LQR gradient of the one-region policy that acted (lqr1d, lqr2d),
  is exact under a seed, and its tables add up;
* both commands on the command line: JSON keys, plots, one-line errors.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_in_process, record_run

import replay
from gaps import Config, train
from gaps.envs import make_env
from gaps.lqr_exact import expected_return_grad_offset
from gaps.split_test import SplitTestSettings, decide
from recorders.mcap_recorder import McapRecorder
from replay.calibrate import SearchGradients, calibrate, null_valid_counts, search_gradients
from replay.truth import search_truth, truth

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
TESTS = [("angles", "none"), ("angles", "holm"), ("angles", "bh"), ("inner-product", "none"),
         ("inner-product", "holm"), ("inner-product", "bh")]


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([17320, *key]))


def _synthetic(key: int, k: int, n: int, p: int, mu_l, mu_r, rho: float, zero_rate: float = 0.1) -> SearchGradients:
    """K candidates sharing N trajectories (candidate j mixes a common and its own part), with
    E g_l = mu_l, E g_r = mu_r and within-trajectory correlation rho."""
    rng = _rng(key)
    common = rng.standard_normal((1, n, p))
    z1 = 0.8 * common + 0.6 * rng.standard_normal((k, n, p))
    z2 = rng.standard_normal((k, n, p))
    left = np.asarray(mu_l) + z1
    right = np.asarray(mu_r) + rho * z1 + math.sqrt(1 - rho**2) * z2
    zl, zr = rng.random((k, n)) < zero_rate, rng.random((k, n)) < zero_rate
    return SearchGradients(np.where(zl[..., None], 0.0, left), np.where(zr[..., None], 0.0, right), zl, zr)


def _settings(test, correction, alpha=0.05):
    return SplitTestSettings(alpha, 50, 10, test=test, correction=correction)


# --------------------------------------------------------------------------------------------
# The null
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("null", ["sign-flip", "permute"])
def test_null_is_exact_under_a_seed(null):
    g = _synthetic(1, 20, 60, 2, [0.3, 0.0], [-0.3, 0.1], -0.4)
    for test, correction in TESTS:
        s = _settings(test, correction, 0.2)
        a = null_valid_counts(g, s, null, 64, _rng(2))
        b = null_valid_counts(g, s, null, 64, _rng(2))
        np.testing.assert_array_equal(a, b)
    c = null_valid_counts(g, _settings("angles", "none", 0.2), null, 64, _rng(3))
    assert not np.array_equal(c, null_valid_counts(g, _settings("angles", "none", 0.2), null, 64, _rng(2)))


@pytest.mark.parametrize("p", [1, 3])
def test_sign_flip_shortcuts_equal_the_direct_evaluation(p):
    """The matrix-product shortcuts give the counts of running the test on flipped gradients."""
    g = _synthetic(4, 25, 80, p, np.full(p, 0.4), np.full(p, -0.3), -0.5)
    draws = 100
    signs = _rng(5).choice(np.array([-1.0, 1.0]), size=(draws, 80))
    seen = {}
    for test, correction in TESTS:
        s = _settings(test, correction, 0.2)
        fast = null_valid_counts(g, s, "sign-flip", draws, _rng(5))
        right = g.right[None] * signs[:, None, :, None]
        direct = decide(np.broadcast_to(g.left, right.shape), right, np.broadcast_to(g.zero_left, right.shape[:-1]),
                        np.broadcast_to(g.zero_right, right.shape[:-1]), s).sum(axis=-1)
        np.testing.assert_array_equal(fast, direct, err_msg=f"{test}/{correction}")
        seen[test, correction] = int(direct.sum())
    assert seen["angles", "none"] > 0 and seen["inner-product", "none"] > 0, seen  # not vacuous


def test_permute_null_re_pairs_trajectories():
    g = _synthetic(6, 10, 30, 1, [0.5], [-0.5], -0.6)
    draws = 40
    perms = _rng(7).permuted(np.tile(np.arange(30), (draws, 1)), axis=1)
    s = _settings("inner-product", "none", 0.3)
    counts = null_valid_counts(g, s, "permute", draws, _rng(7))
    direct = [decide(g.left, g.right[:, pi], g.zero_left, g.zero_right[:, pi], s).sum() for pi in perms]
    np.testing.assert_array_equal(counts, direct)


@pytest.mark.parametrize("test,correction", [("inner-product", "none"), ("inner-product", "holm"),
                                             ("inner-product", "bh"), ("angles", "none")])
def test_null_valid_rate_at_most_alpha_where_h0_holds(test, correction):
    """H0 holds (<mu_l, mu_r> = 0): the valid rate under the sign-flip null stays within alpha
    plus Monte-Carlo error (per candidate; corrected tests per search), and for the inner-product
    test so does the observed one."""
    alpha, k, n = 0.05, 30, 100
    rates, observed = [], []
    for key in range(6):
        g = _synthetic(10 + key, k, n, 1, [0.4], [0.0], -0.5)
        s = _settings(test, correction, alpha)
        counts = null_valid_counts(g, s, "sign-flip", 200, _rng(20 + key))
        valid = decide(g.left, g.right, g.zero_left, g.zero_right, s)
        if correction == "none":
            rates.append(counts.mean() / k)
            observed.append(valid.mean())
        else:  # the family-wise rate: searches with any valid candidate
            rates.append(np.mean(counts > 0))
            observed.append(float(valid.any()))
    assert np.mean(rates) <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / (200 * 6)), rates
    if test == "inner-product":
        assert np.mean(observed) <= alpha + 3 * math.sqrt(alpha / 6), observed


def test_the_angle_test_is_not_a_test_of_eq_38():
    """Property of Appendix B, measured (docs/algorithm.md): with the within-trajectory
    correlation left and right gradients have (they share the reward-to-go), per-trajectory
    angles concentrate at pi although the mean gradients are orthogonal, so the angle test finds
    most candidates valid where eq. 38 fails. And in 1-D, where angles are 0 or pi, 2R^2/n is
    chi^2 with 1 degree of freedom, so its 2-dof p-value is anti-conservative at small levels:
    Holm over 30 candidates lets ~3x alpha of null searches through."""
    alpha, k, n = 0.05, 30, 100
    g = _synthetic(40, k, n, 1, [0.4], [0.0], -0.5)
    assert decide(g.left, g.right, g.zero_left, g.zero_right, _settings("angles", "none")).mean() > 0.5
    assert decide(g.left, g.right, g.zero_left, g.zero_right, _settings("inner-product", "none")).mean() < 0.2
    rates = [np.mean(null_valid_counts(_synthetic(50 + key, k, n, 1, [0.4], [0.0], -0.5), _settings("angles", "holm"),
                                       "sign-flip", 200, _rng(60 + key)) > 0) for key in range(4)]
    assert np.mean(rates) > 2 * alpha, rates


def test_calibrate_sees_real_structure():
    """H1 holds strongly: observed valid candidates far above the null's."""
    g = _synthetic(30, 30, 100, 1, [0.6], [-0.6], -0.5)
    s = _settings("inner-product", "holm")
    observed = decide(g.left, g.right, g.zero_left, g.zero_right, s).sum()
    null = null_valid_counts(g, s, "sign-flip", 200, _rng(31))
    assert observed >= 20 and null.mean() < 1


# --------------------------------------------------------------------------------------------
# calibrate on records
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def retry_record(tmp_path_factory):
    """lqr1d with retries: many searches, some splits."""
    path = tmp_path_factory.mktemp("cal") / "run.mcap"
    config = Config(env="lqr1d", algo="gaps", iterations=200, optimizer="adam", step_size=0.01, max_splits=3,
                    expansion_retries=20, seed=3, eval_episodes=200)
    record_run(config, path)
    return path


def test_calibrate_on_a_record(retry_record):
    run = replay.open(retry_record)
    c = calibrate(run, draws=50, seed=4)
    d = c.summary()
    searches = run.searches
    assert d["searches"] == len(searches) > 3 and d["applied_splits"] == len(run.splits) > 0
    for x, s in zip(c.searches, searches):  # the recorded test re-run on the recomputed gradients
        assert x.observed_valid == x.recorded_valid == int(s.result.test.valid.sum())
        assert x.applied == s.result.found and len(x.null_valid) == 50
    assert d["searches_with_valid"] == sum(s.result.found for s in searches)
    expected = sum(x.null_found_rate for x in c.searches)
    assert d["null_expected"] == pytest.approx(expected)
    assert d["valid"] == sum(x.observed_valid for x in c.searches)
    # Exact under the seed, and per search: a subset gives the same null arrays.
    again = calibrate(run, draws=50, seed=4)
    for a, b in zip(c.searches, again.searches):
        np.testing.assert_array_equal(a.null_valid, b.null_valid)
    other = calibrate(run, draws=50, seed=4, split_test="inner-product", correction="bh", alpha=0.1)
    assert other.split_test == "inner-product" and other.correction == "bh" and other.alpha == 0.1
    assert [x.recorded_valid for x in other.searches] == [x.recorded_valid for x in c.searches]
    with pytest.raises(ValueError):
        calibrate(run, draws=0)
    with pytest.raises(ValueError):
        calibrate(run, null="bootstrap")


def test_search_gradients_use_the_records_zero_rule():
    """On the old Minigolf record the recomputed exact-rule zeros reproduce the recorded angle counts."""
    run = replay.open(REPO / "tests" / "data" / "legacy-minigolf-gaps.mcap")
    for s in run.searches:
        g = search_gradients(run, s)
        usable = (~(g.zero_left | g.zero_right)).sum(axis=1)
        np.testing.assert_array_equal(usable, s.result.test.n_angles)


# --------------------------------------------------------------------------------------------
# truth
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lqr2d_record(tmp_path_factory):
    """A forced attempt at iteration 4 of lqr2d: one region, a constant-action policy."""
    path = tmp_path_factory.mktemp("truth") / "lqr2d.mcap"
    config = Config(env="lqr2d", algo="gaps", iterations=6, max_epoch_iterations=5, seed=1, eval_episodes=0)
    rec = McapRecorder(path, command_line=["test"])
    train(config, rec)
    rec.close()
    return path


@pytest.mark.parametrize("which", ["lqr1d", "lqr2d"])
def test_truth_agrees_with_the_exact_lqr_gradient(which, lqr2d_record):
    """The search at a one-region policy (a = theta + sigma eps everywhere): E g_l + E g_r is the
    exact gradient of J at theta (gaps.lqr_exact), within 4 standard errors, for every candidate."""
    run = replay.open(SAMPLE if which == "lqr1d" else lqr2d_record)
    index = next(i for i, s in enumerate(run.searches) if run.partition_at(s.iteration).n_regions == 1)
    s = run.searches[index]
    c = run.config
    theta = run.params_at(s.iteration)
    env = make_env(c.env)
    exact = expected_return_grad_offset(env, np.zeros((env.action_dim, env.state_dim)), theta, c.sigma, c.horizon, c.gamma)
    t = search_truth(run, index, episodes=100_000)
    assert np.linalg.norm(exact) > 1.0  # not at the optimum: the comparison has teeth
    for cand in t.candidates:
        parent = cand.mean_left + cand.mean_right
        se = cand.se_left + cand.se_right  # >= the parent's standard error (triangle inequality)
        assert np.all(np.abs(parent - exact) < 4 * se), (parent, exact, se)
        assert np.all(se < 0.5 * np.linalg.norm(exact))
    assert t.seed_spawn_key == (s.iteration, 3, s.attempt)


def test_truth_exact_under_seed_and_tables_add_up():
    run = replay.open(SAMPLE)
    a = truth(run, [0, 1], episodes=4000, seed=5)
    b = truth(run, [0, 1], episodes=4000, seed=5)
    assert a.as_dict() == b.as_dict()
    c = truth(run, [0], episodes=4000, seed=6)
    assert c.searches[0].candidates[0].mean_left != a.searches[0].candidates[0].mean_left
    d = a.summary()
    table = d["confusion"]
    assert sum(v for row in table.values() for v in row.values()) == d["candidates"] == 100
    assert table["valid"]["yes"] + table["valid"]["no"] + table["valid"]["undetermined"] == sum(
        int(s.result.test.valid.sum()) for s in run.searches)
    for s in a.searches:
        assert 1 <= s.chosen_rank <= len(s.candidates)
        for cand in s.candidates:
            low, high = cand.inner_product_ci
            assert low <= cand.inner_product <= high
            assert cand.improvement == pytest.approx(-2 * 0.001 * cand.inner_product)  # constant step 0.001
            assert 0.0 <= cand.expected_angle <= np.pi
            assert (cand.opposite == "yes") == (high < 0)


def test_truth_improvement_uses_adams_preconditioner(retry_record):
    run = replay.open(retry_record)
    s = run.searches[0]
    t = search_truth(run, 0, episodes=2000)
    assert t.step.startswith("Adam")
    state = run.iteration(s.iteration - 1).optimizer_state
    c = run.config
    r = s.result.region
    v_hat = state["v"][r] / (1 - c.adam_beta2 ** int(state["t"]))
    w = run.iteration(s.iteration).step_size / (np.sqrt(v_hat) + c.adam_eps)
    for cand in t.candidates:
        assert cand.improvement == pytest.approx(-2 * w * cand.inner_product, rel=1e-9)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def gaps_cli(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, timeout=300,
                          env=env)


_main = cli_in_process


def test_cli_calibrate_and_truth(retry_record, tmp_path, capsys):
    path = str(retry_record)
    out = gaps_cli("replay", "calibrate", path, "--draws", "30", "--json", "--plot", str(tmp_path / "c.png"))
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for key in ("searches", "searches_with_valid", "null_expected", "z", "valid_rate", "null_valid_rate",
                "applied_splits", "applied_null_split_rate", "per_search"):
        assert key in d, key
    assert (tmp_path / "c.png").stat().st_size > 1000
    code, text, _ = _main(capsys, "replay", "calibrate", path, "--draws", "30", "--null", "permute",
                          "--split-test", "inner-product")
    assert code == 0 and "inner-product/none" in text and "permute null" in text
    code, text, _ = _main(capsys, "replay", "truth", path, "--search", "0", "--episodes", "2000", "--json")
    assert code == 0
    d = json.loads(text)
    assert d["searches"] == 1 and set(d["confusion"]) == {"valid", "invalid"}
    assert d["per_search"][0]["seed_spawn_key"][1] == 3
    assert "truly opposite" in _main(capsys, "replay", "truth", path, "--search", "0", "--episodes", "500")[1]
    for bad in (["replay", "calibrate", path, "--draws", "0"], ["replay", "calibrate", path, "--alpha", "2"],
                ["replay", "calibrate", path, "--null", "boot"], ["replay", "truth", path, "--search", "999"],
                ["replay", "truth", path, "--search", "0", "--episodes", "1"], ["replay", "truth", path],
                ["replay", "whatif", path, "--search", "0", "--split-test", "nope"]):
        code, _, err = _main(capsys, *bad)
        assert code == 2 and len(err.strip().splitlines()) == 1, (bad, err)
        assert "Traceback" not in err
    code, text, _ = _main(capsys, "replay", "whatif", path, "--search", "0", "--split-test", "inner-product",
                          "--split-correction", "holm")
    assert code == 0 and "inner-product / holm in the what-if" in text


def test_cli_train_with_the_inner_product_test(tmp_path, capsys):
    code, _, err = _main(capsys, "train", "--env", "lqr1d", "--iterations", "30", "--split-test", "inner-product",
                         "--split-correction", "bh", "--quiet", "--no-rerun", "--out", str(tmp_path / "r"))
    assert code == 0, err
    run = replay.open(tmp_path / "r.mcap")
    assert run.config.split_test == "inner-product" and run.config.split_correction == "bh"
    assert replay.recheck(run).ok
    code, _, err = _main(capsys, "train", "--split-test", "t-test", "--no-record")
    assert code == 2 and "Traceback" not in err
