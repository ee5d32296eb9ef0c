"""gaps report --paper: table1.csv, one row per (env, algo, variant), variants named from the
records' settings against the environment's preset."""

from __future__ import annotations

import csv
from dataclasses import asdict

import numpy as np
import pytest
from conftest import record_config

from gaps.config import GAPS_ONLY, Config
from gaps.train import train
from replay.report import TABLE1_COLUMNS, report, settings_of_config, variant_of
from replay.run import open_run


def _variant(**settings) -> str:
    c = Config(**settings).resolved()
    return variant_of(c.env, c.algo, settings_of_config(asdict(c)))


def test_variants_are_named_by_what_differs_from_the_preset():
    assert _variant(env="halfcheetah", algo="gpomdp") == "preset"
    assert _variant(env="halfcheetah", algo="gpomdp", seed=3, threads=2, eval_episodes=7) == "preset"
    assert _variant(env="halfcheetah", algo="gpomdp", step_size=0.01) == "preset"  # the preset's own value, given
    assert _variant(env="halfcheetah", algo="gpomdp", sigma=0.1, step_size=0.001) == "public-code"
    assert _variant(env="halfcheetah", algo="gpomdp", sigma=0.1) == "sigma=0.1"
    assert _variant(env="halfcheetah", algo="gpomdp", step_size=0.001, batch=50) == "batch=50 step_size=0.001"
    assert _variant(env="swimmer", algo="gaps", split_test="inner-product", split_window=10) == "pooled"
    # pooled with anything else changed is not "pooled"
    assert _variant(env="swimmer", algo="gaps", split_test="inner-product", split_window=10, alpha=0.1) == \
        "alpha=0.1 split_test=inner-product split_window=10"
    assert _variant(env="ant", algo="gaps", sigma=0.1, alpha=0.1, max_splits=10, expansion_retries=1000, batch=200,
                    optimizer="adam", step_size=0.1) == "public-code"
    assert _variant(env="halfcheetah", algo="gaps", sigma=0.1, alpha=0.1, max_splits=10, expansion_retries=1000,
                    batch=200) == "public-code"
    assert _variant(env="lqr1d", algo="gaps", sigma=0.1, alpha=0.1, max_splits=5, expansion_retries=1000,
                    iterations=500) == "public-code"
    # the same settings on another env or algo are not its public code
    assert _variant(env="lqr1d", algo="gpomdp", sigma=0.1, step_size=0.001) == "sigma=0.1 step_size=0.001"


# a value other than the default for every GAPS-only setting
GAPS_ONLY_VALUES = {"alpha": 0.2, "candidates": 7, "min_angles": 3, "split_test": "inner-product",
                    "split_correction": "holm", "split_window": 5, "split_ess_floor": 0.3, "max_splits": 2,
                    "expansion_retries": 5, "axis_order": "shuffle", "convergence_window": 3,
                    "convergence_threshold": 100.0, "max_epoch_iterations": 4}


def test_gaps_only_settings_change_no_bit_of_a_gpomdp_run_and_make_no_row_of_their_own(tmp_path):
    assert set(GAPS_ONLY_VALUES) == set(GAPS_ONLY)
    defaults = asdict(Config())
    assert all(defaults[k] != v for k, v in GAPS_ONLY_VALUES.items())  # (each value is really another one)
    base = train(Config(env="lqr2d", algo="gpomdp", iterations=12, seed=3))
    for name, value in GAPS_ONLY_VALUES.items():
        other = train(Config(env="lqr2d", algo="gpomdp", iterations=12, seed=3, **{name: value}))
        assert other.J.tobytes() == base.J.tobytes(), name
        assert other.policy.K.tobytes() == base.policy.K.tobytes(), name
        assert _variant(env="halfcheetah", algo="gpomdp", **{name: value}) == "preset", name
    # a report puts such a run in the preset's row and says nothing of settings it does not use
    folder = tmp_path / "runs"
    folder.mkdir()
    small = {"env": "lqr1d", "algo": "gpomdp", "iterations": 1000, "eval_episodes": 20}  # (lqr1d's preset length)
    record_config({**small, "seed": 0}, folder / "a.mcap")
    record_config({**small, "seed": 1, "alpha": 0.2, "split_window": 5}, folder / "b.mcap")
    result = report(folder, paper=True)
    (row,) = result.rows
    assert row["variant"] == "preset" and row["seeds"] == 2 and row["settings"] == ""
    assert "alpha" not in (folder / "report.md").read_text()
    # (for GAPS they are settings: a row of their own)
    assert _variant(env="halfcheetah", algo="gaps", alpha=0.2) == "alpha=0.2"
    assert _variant(env="halfcheetah", algo="gpomdp", sigma=0.1, step_size=0.001, alpha=0.1,
                    max_splits=10) == "public-code"


RUNS = {  # record name: (settings, expected variant)
    "preset-0": ({"env": "lqr1d", "algo": "gpomdp", "seed": 0}, "preset"),
    "preset-1": ({"env": "lqr1d", "algo": "gpomdp", "seed": 1}, "preset"),
    "public-0": ({"env": "lqr1d", "algo": "gpomdp", "seed": 0, "sigma": 0.1, "step_size": 0.001, "iterations": 500},
                 "public-code"),
    "sigma-0": ({"env": "lqr1d", "algo": "gpomdp", "seed": 0, "sigma": 0.1, "eval_episodes": 500}, "sigma=0.1"),
    "pooled-0": ({"env": "lqr1d", "algo": "gaps", "seed": 0, "split_test": "inner-product", "split_window": 10,
                  "eval_episodes": 500}, "pooled"),
}


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    folder = tmp_path_factory.mktemp("table1")
    for name, (settings, _) in RUNS.items():
        (folder / name).mkdir()
        record_config(settings, folder / name / "run.mcap")
    report(folder, paper=True, command_line="gaps report test --paper")
    with open(folder / "table1.csv", newline="") as f:
        lines = list(csv.reader(f))
    return folder, lines


def test_table1_csv_has_one_row_per_variant_with_the_records_numbers(table1):
    folder, lines = table1
    assert tuple(lines[0]) == TABLE1_COLUMNS
    rows = {(r["env"], r["algo"], r["variant"]): r for r in (dict(zip(lines[0], line)) for line in lines[1:])}
    assert set(rows) == {("lqr1d", "gpomdp", "preset"), ("lqr1d", "gpomdp", "public-code"),
                         ("lqr1d", "gpomdp", "sigma=0.1"), ("lqr1d", "gaps", "pooled")}
    for key in rows:  # each row's J is the mean of its own records' evaluations, read here directly
        names = [n for n, (_, variant) in RUNS.items() if variant == key[2]]
        evaluations = []
        for n in names:
            with open_run(folder / n / "run.mcap") as run:
                evaluations.append(run.evaluation.J)
                params, splits = run.policy_at(run.n_iterations).n_params, len(run.splits)
        row = rows[key]
        assert int(row["seeds"]) == len(names)
        assert float(row["J_mean"]) == pytest.approx(np.mean(evaluations), rel=1e-12)
        if len(names) == 1:
            assert row["J_ci_low"] == row["J_ci_high"] == ""  # no interval over one seed
            assert float(row["params_mean"]) == params and float(row["splits_mean"]) == splits
        else:
            assert float(row["J_ci_low"]) < float(row["J_mean"]) < float(row["J_ci_high"])
    assert rows[("lqr1d", "gpomdp", "preset")]["paper_J"] == "-16.8"
    assert rows[("lqr1d", "gpomdp", "preset")]["paper_d"] == "1"
    assert rows[("lqr1d", "gaps", "pooled")]["paper_d"] == "10"
    md = (folder / "report.md").read_text()
    assert "| 1 | public-code |" in md and "| 10 | pooled |" in md  # (paper d, variant)


def test_the_csvs_end_lines_with_lf_not_the_csv_modules_crlf(table1):
    folder, _ = table1  # (committed under docs/: a CRLF file diffs as one changed line per row)
    for name in ("table1.csv", "report.csv"):
        text = (folder / name).read_bytes()
        assert b"\r" not in text and text.count(b"\n") == len(text.splitlines()) > 1


def test_no_table1_csv_without_paper(table1, tmp_path):
    folder, _ = table1
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "run.mcap").write_bytes((folder / "preset-0" / "run.mcap").read_bytes())
    report(tmp_path)
    assert (tmp_path / "report.csv").exists() and not (tmp_path / "table1.csv").exists()


def test_figures_name_rows_by_variant_with_paper_and_by_settings_without(table1):
    from replay.report import _row_name  # noqa: PLC0415

    folder, _ = table1
    rows = report(folder, paper=True, out=folder / "again").rows
    by_variant = {row["variant"]: row for row in rows}
    assert _row_name(by_variant["public-code"], True, "\n") == "public-code"
    assert _row_name(by_variant["sigma=0.1"], True, ", ") == "sigma=0.1"
    # without --paper: the settings that differ between the rows of the (env, algo)
    assert _row_name(by_variant["public-code"], False, "\n") == "iterations=500\nsigma=0.1\nstep_size=0.001"
    assert _row_name(by_variant["pooled"], False, ", ") == ""  # the only gaps row


def test_an_env_whose_every_run_was_cut_has_a_row_but_no_learning_figure(table1, tmp_path):
    folder, _ = table1
    whole = record_config({"env": "lqr2d", "algo": "gpomdp", "seed": 0, "iterations": 30}, tmp_path / "whole.mcap")
    (tmp_path / "runs").mkdir()
    data = whole.read_bytes()
    (tmp_path / "runs" / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])  # a run cut short
    (tmp_path / "runs" / "preset-0.mcap").write_bytes((folder / "preset-0" / "run.mcap").read_bytes())
    result = report(tmp_path / "runs", paper=True)
    lqr2d = [row for row in result.rows if row["env"] == "lqr2d"]
    assert len(lqr2d) == 1 and lqr2d[0]["seeds"] == 0 and lqr2d[0]["cut_runs"]
    names = {p.split("/")[-1] for p in result.figures}
    assert "learning-lqr1d.png" in names and "learning-lqr2d.png" not in names
