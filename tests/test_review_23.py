"""Review of issue 23's Table 1 tooling: gaps report --paper (table1.csv), the studies'
table1_markdown.py --fill and table1_diagnostics.py."""

from __future__ import annotations

import csv
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from conftest import record_config
from scipy import stats

from gaps.config import Config
from replay.report import report, settings_of_config, variant_of
from replay.run import open_run


SMALL = {"env": "lqr1d", "algo": "gpomdp", "iterations": 5, "eval_episodes": 50}


def _table1(folder: Path) -> dict[tuple[str, str, str], dict]:
    with open(folder / "table1.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keys = [(r["env"], r["algo"], r["variant"]) for r in rows]
    assert len(set(keys)) == len(keys), keys  # (env, algo, variant) names one row
    return dict(zip(keys, rows))


@pytest.fixture(scope="module")
def seeds_folder(tmp_path_factory):
    """Three seeds with an evaluation, a fourth of the same settings without one (eval_episodes
    is not a setting: it is in the same row)."""
    folder = tmp_path_factory.mktemp("seeds")
    for seed in range(3):
        record_config({**SMALL, "seed": seed}, folder / f"s{seed}.mcap")
    record_config({**SMALL, "seed": 3, "eval_episodes": 0}, folder / "s3.mcap")
    report(folder, paper=True)
    return folder


def _evaluations(paths) -> list[float]:
    out = []
    for p in paths:
        with open_run(p) as run:
            out.append(run.evaluation.J)
    return out


def test_table1_says_how_many_seeds_its_J_stands_on(seeds_folder):
    (row,) = _table1(seeds_folder).values()
    J = _evaluations(seeds_folder / f"s{s}.mcap" for s in range(3))
    assert int(row["seeds"]) == 4  # the runs of the row (d and splits are over them)
    assert int(row["J_seeds"]) == 3  # the evaluated J is over the three with an evaluation
    assert float(row["J_mean"]) == pytest.approx(np.mean(J), rel=1e-12)
    md = (seeds_folder / "report.md").read_text()
    assert "| 4 (J of 3) |" in md


def test_the_interval_is_scipys_t_interval_over_seeds(seeds_folder):
    (row,) = _table1(seeds_folder).values()
    J = np.array(_evaluations(seeds_folder / f"s{s}.mcap" for s in range(3)))
    low, high = stats.t.interval(0.95, len(J) - 1, loc=J.mean(), scale=stats.sem(J))
    assert float(row["J_ci_low"]) == pytest.approx(low, rel=1e-12)
    assert float(row["J_ci_high"]) == pytest.approx(high, rel=1e-12)


def _variant(**settings) -> str:
    c = Config(**settings).resolved()
    return variant_of(c.env, c.algo, settings_of_config(asdict(c)))


def test_variants_that_differ_have_different_names(tmp_path):
    # (4 significant digits named both "sigma=0.31": two rows of table1.csv with one name)
    assert _variant(env="lqr1d", algo="gpomdp", sigma=0.31) == "sigma=0.31"
    assert _variant(env="lqr1d", algo="gpomdp", sigma=0.3100001) == "sigma=0.3100001"
    assert _variant(env="halfcheetah", algo="gpomdp", sigma=0.1, step_size=0.001) == "public-code"
    record_config({**SMALL, "sigma": 0.31}, tmp_path / "a.mcap")
    record_config({**SMALL, "sigma": 0.3100001}, tmp_path / "b.mcap")
    report(tmp_path, paper=True)
    assert set(_table1(tmp_path)) == {("lqr1d", "gpomdp", "iterations=5 sigma=0.31"),
                                      ("lqr1d", "gpomdp", "iterations=5 sigma=0.3100001")}
