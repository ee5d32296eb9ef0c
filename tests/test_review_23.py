"""Review of issue 23's Table 1 tooling: gaps report --paper (table1.csv), the studies'
table1_markdown.py --fill and table1_diagnostics.py."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from conftest import record_config
from scipy import stats

from gaps.config import Config
from gaps.rollout import Batch
from replay.report import report, settings_of_config, variant_of
from replay.run import open_run

REPO = Path(__file__).resolve().parent.parent
STUDIES = REPO / "benchmarks" / "studies"
sys.path.insert(0, str(STUDIES))

import gpomdp_collapse  # noqa: E402
import table1_diagnostics  # noqa: E402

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


def test_only_gaps_runs_are_the_pooled_variant():
    """(A GPOMDP run given the pooled split test's flags, which it does not use, was named "pooled";
    it is the preset GPOMDP run: tests/test_report_variants.py checks that those flags change no bit of it.)"""
    assert _variant(env="lqr1d", algo="gaps", split_test="inner-product", split_window=10) == "pooled"
    assert _variant(env="lqr1d", algo="gpomdp", split_test="inner-product", split_window=10) == "preset"


def test_a_report_without_paper_leaves_no_table1_csv_of_earlier_records(seeds_folder, tmp_path):
    """(`gaps sweep` says "next: gaps report DIR", without --paper: table1.csv stayed, of the
    earlier records, beside the new report.csv, and table1_markdown.py read the two together.)"""
    for name in ("s0.mcap", "s1.mcap"):
        (tmp_path / name).write_bytes((seeds_folder / name).read_bytes())
    report(tmp_path, paper=True)
    assert (tmp_path / "table1.csv").is_file()
    (tmp_path / "s2.mcap").write_bytes((seeds_folder / "s2.mcap").read_bytes())
    report(tmp_path)
    assert not (tmp_path / "table1.csv").exists()
    # a link there is the user's: neither followed nor removed
    (tmp_path / "mine.csv").write_text("mine")
    (tmp_path / "table1.csv").symlink_to("mine.csv")
    report(tmp_path)
    assert (tmp_path / "table1.csv").is_symlink() and (tmp_path / "mine.csv").read_text() == "mine"


def test_a_setting_given_as_an_int_is_the_same_setting_as_its_float(tmp_path):
    """Config(sigma=1) keeps the int (the CLI gives floats, a script may not): its runs were a row
    of their own beside sigma=1.0's, with the same variant name, and a copy of one run in each was
    not seen as the same run."""
    a = record_config({**SMALL, "sigma": 1, "seed": 0}, tmp_path / "a.mcap")
    record_config({**SMALL, "sigma": 1.0, "seed": 1}, tmp_path / "b.mcap")
    (tmp_path / "copy").mkdir()
    record_config({**SMALL, "sigma": 1.0, "seed": 0}, tmp_path / "copy" / "a.mcap")
    result = report(tmp_path, paper=True)
    (row,) = result.rows
    assert row["seeds"] == 2 and row["variant"] == "iterations=5 sigma=1.0"
    assert result.duplicates == [(str(tmp_path / "copy" / "a.mcap"), str(a))]


def test_a_row_of_runs_from_other_commits_or_platforms_is_named(seeds_folder, tmp_path):
    """The report's provenance named the machine the report was made on, not the records'
    platforms, and a row pooling runs of two commits or two platforms said nothing of it."""
    from replay.report import collect, markdown, Report, summarize  # noqa: PLC0415

    runs, _ = collect([seeds_folder])
    assert len({r.platform for r in runs}) == 1 and runs[0].platform  # (the records' own `numerics` line)
    here = markdown(Report(seeds_folder, runs, summarize(runs, True), [], [], [], True, inputs=[seeds_folder]), "")
    assert f"- Records computed on: {runs[0].platform} (4 records)" in here
    assert "different commits" not in here and "different platforms" not in here
    runs[0].platform, runs[1].git_commit = "aarch64; numpy SIMD baseline NEON", "0123456789abcdef"
    mixed = markdown(Report(seeds_folder, runs, summarize(runs, True), [], [], [], True, inputs=[seeds_folder]), "")
    assert "- Records computed on: aarch64; numpy SIMD baseline NEON (1 record)" in mixed
    assert "- **Runs of different commits** in one row: lqr1d gpomdp (iterations=5): `0123456789ab`" in mixed
    assert "- **Runs of different platforms** in one row: lqr1d gpomdp (iterations=5)" in mixed


def test_runs_made_from_uncommitted_changes_are_named(seeds_folder):
    """(The commit check read only git_commit: a run of a dirty checkout passed for its commit's code.)"""
    from replay.report import collect, markdown, Report, summarize  # noqa: PLC0415

    runs, _ = collect([seeds_folder])
    assert {r.git_dirty for r in runs} <= {"true", "false", "unknown (not a git checkout)"}
    for r in runs:
        r.git_dirty = "false"
    runs[2].git_dirty = "true"
    text = markdown(Report(seeds_folder, runs, summarize(runs, True), [], [], [], True, inputs=[seeds_folder]), "")
    assert "- **Runs made from uncommitted changes** in one row (1 of 4; their code is not their commit's): " \
           "lqr1d gpomdp (iterations=5)" in text
    assert f"`{runs[2].git_commit[:12] or 'unknown'}` (1 of them with uncommitted changes)" in text
    for r in runs:
        r.git_dirty = "false"
    assert "uncommitted" not in markdown(Report(seeds_folder, runs, summarize(runs, True), [], [], [], True,
                                                inputs=[seeds_folder]), "")


# -- benchmarks/studies/table1_markdown.py --fill -----------------------------------------------

# (the figures' begin line ends in CRLF: a marker line of a CRLF file is a marker line)
DOC = ("# Table 1\r\nsome words, é, kept as they are\r\n\r\n<!-- table: begin -->\nold table\n<!-- table: end -->\r\n"
       "between\n\n<!-- runs: begin -->\nold runs\n<!-- runs: end -->\n<!-- figures: begin -->\r\n"
       "<!-- figures: end -->\ntail without a newline").encode()


def _fill(report_dir: Path, doc: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(STUDIES / "table1_markdown.py"), str(report_dir), "--fill", str(doc)],
                          capture_output=True, text=True, timeout=120)


def _blocks_removed(data: bytes) -> bytes:
    out, rest = b"", data
    for name in (b"table", b"runs", b"figures"):
        begin, end = b"<!-- " + name + b": begin -->", b"<!-- " + name + b": end -->"
        head, _, rest = rest.partition(begin)
        _, _, rest = rest.partition(end)
        out += head + begin + end
    return out + rest


def test_fill_keeps_everything_outside_its_blocks_byte_for_byte(seeds_folder, tmp_path):
    doc = tmp_path / "table1.md"
    doc.write_bytes(DOC)
    done = _fill(seeds_folder, doc)
    assert done.returncode == 0, done.stderr
    new = doc.read_bytes()
    assert _blocks_removed(new) == _blocks_removed(DOC)
    assert b"old table" not in new and b"| lqr1d | gpomdp |" in new and b"![final-J](figures/final-J.png)" in new


def _refused(done: subprocess.CompletedProcess) -> str:
    assert done.returncode != 0
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    return done.stderr


def test_fill_never_writes_through_a_link(seeds_folder, tmp_path):
    target = tmp_path / "real.md"
    target.write_bytes(DOC)
    (tmp_path / "link.md").symlink_to(target)
    assert "link" in _refused(_fill(seeds_folder, tmp_path / "link.md"))
    assert target.read_bytes() == DOC and (tmp_path / "link.md").is_symlink()


@pytest.mark.parametrize("case", ["no table1.csv", "no report.md", "duplicated markers", "missing marker",
                                  "end before begin", "no doc"])
def test_fill_refuses_bad_input_in_one_line_and_leaves_the_doc(seeds_folder, tmp_path, case):
    folder = tmp_path / "rep"
    folder.mkdir()
    for name in ("table1.csv", "report.csv", "report.md"):
        (folder / name).write_bytes((seeds_folder / name).read_bytes())
    doc, data = tmp_path / "table1.md", DOC
    if case == "no table1.csv":
        (folder / "table1.csv").unlink()
    elif case == "no report.md":
        (folder / "report.md").unlink()
    elif case == "duplicated markers":
        data = DOC + b"\n<!-- runs: begin -->\nmine\n<!-- runs: end -->\n"
    elif case == "missing marker":
        data = DOC.replace(b"<!-- figures: end -->", b"")
    elif case == "end before begin":
        data = DOC.replace(b"<!-- runs: begin -->\nold runs\n<!-- runs: end -->",
                           b"<!-- runs: end -->\nold runs\n<!-- runs: begin -->")
    if case != "no doc":
        doc.write_bytes(data)
    _refused(_fill(folder, doc))
    if case == "no doc":
        assert not doc.exists()
    else:
        assert doc.read_bytes() == data
    assert sorted(os.listdir(tmp_path)) == (["rep"] if case == "no doc" else ["rep", "table1.md"])  # no temp file left


# -- benchmarks/studies/table1_diagnostics.py -----------------------------------------------------

def test_the_clipped_share_counts_only_steps_that_were_taken():
    """An Ant episode that terminated keeps drawing actions at its frozen last state; those
    steps were never taken and are not in the share of actions outside [-1, 1]."""
    alive = np.array([[True, True, False, False], [True, True, True, True]])
    actions = np.where(alive, 2.0, 0.0)[:, :, None] * np.array([1.0, 0.5])  # (2, 4, 2): taken steps 1 of 2 outside
    batch = Batch(states=np.zeros((2, 5, 3)), actions=actions, rewards=np.zeros((2, 4)), alive=alive,
                  regions=np.zeros((2, 4), dtype=np.int64))
    assert table1_diagnostics.outside_share(batch) == pytest.approx(0.5)


def test_the_collapse_study_measures_the_last_iteration_and_marks_the_best(tmp_path):
    """(It stopped at iteration n - 2, as if the last update had no policy after it: the final
    policy is that one. Its `--summary` called batch n - 2 the last batch, and a best J at the
    last iteration was shown unmarked at n - 2.)"""
    path = record_config({**SMALL, "iterations": 6}, tmp_path / "run.mcap")
    lines = gpomdp_collapse.describe(path, every=1)
    shown = [int(line.split()[0]) for line in lines[2:] if line.split()[0].isdigit()]
    assert shown == list(range(6))
    with open_run(path) as run:
        J, batch, K = run.series()["J"], run.batch(5), run.params_at(5)
    marked = [line for line in lines[2:] if line[11:13] == " *"]
    assert len(marked) == 1 and int(marked[0].split()[0]) == int(np.argmax(J))
    row = gpomdp_collapse.summary(path, every=1).split("|")
    assert row[8].strip() == f"{np.linalg.norm(K):.2f}"  # the K that drew the last batch
    assert row[9].strip() == f"{np.mean(np.abs(batch.actions[batch.alive]) > 1.0):.0%}"  # the last batch
