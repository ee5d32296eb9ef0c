"""Every task records, and replay (recheck, policy_at) works on it — early-ending episodes included."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import record_run

from gaps import Config
from gaps.events import IterationDone, SplitSearched
from replay.recheck import recheck
from replay.run import open_run


@pytest.mark.parametrize("env", ["minigolf", "swimmer", "halfcheetah", "ant", "two-state", "lqr3d"])
def test_short_gaps_run_records_and_replays(env, tmp_path):
    # Attempts are forced every 2 iterations with a lenient test, so that searches happen.
    # On minigolf, big Adam steps get balls into the hole (or past it) within a few iterations.
    steps = dict(optimizer="adam", step_size=1.0) if env == "minigolf" else {}
    cfg = Config(env=env, algo="gaps", iterations=6, batch=12, horizon=15, convergence_window=2,
                 max_epoch_iterations=2, expansion_retries=10, alpha=0.5, min_angles=2, threads=1, seed=0, **steps)
    path = tmp_path / f"{env}.mcap"
    live = record_run(cfg, path)
    run = open_run(path)
    assert run.complete and run.n_iterations == 6
    assert live.of(SplitSearched), "no search happened: the test would not cover replay of searches"
    report = recheck(run)
    assert report.ok, report.differences[:3]
    iterations = live.of(IterationDone)
    for k in (0, 3, 5):
        np.testing.assert_array_equal(run.policy_at(iteration=k).params, iterations[k].params_before)
    np.testing.assert_array_equal(run.policy_at(epoch=len(run.epochs) - 1).params, iterations[-1].params_after)
    if env == "minigolf":  # episodes end early: the record keeps the alive mask
        assert any(not run.batch(k).alive.all() for k in range(run.n_iterations))
