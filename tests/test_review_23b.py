"""Review 23b: GPOMDP runs and their GAPS-only settings (gaps.config.GAPS_ONLY) outside the
report's rows: the config's validation, replay.scalars' settings label, the report's note on a
left-out copy."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import record_config

import replay
from gaps.config import Config, ConfigError
from gaps.train import train
from replay.report import report


def test_a_gpomdp_run_is_not_refused_for_the_memory_of_split_searches_it_never_makes():
    """(The memory check counted `candidates` x batch for GPOMDP too: `--candidates 10000000`, which
    GPOMDP never reads, refused it as needing 45 GiB per iteration.)"""
    with pytest.raises(ConfigError, match="candidates 10000000"):
        Config(env="lqr1d", algo="gaps", candidates=10_000_000).resolved()  # (GAPS does sample them)
    Config(env="lqr1d", algo="gpomdp", candidates=10_000_000).resolved()
    small = {"env": "lqr1d", "algo": "gpomdp", "iterations": 3, "batch": 10, "eval_episodes": 5, "seed": 2}
    assert train(Config(**small, candidates=10_000_000)).policy.K.tobytes() == train(Config(**small)).policy.K.tobytes()
    with pytest.raises(ConfigError, match="batch 10000000"):  # (its own batch is still checked)
        Config(env="lqr1d", algo="gpomdp", batch=10_000_000, horizon=2000).resolved()


@pytest.fixture(scope="module")
def copies(tmp_path_factory) -> Path:
    """GPOMDP seed 0 at alpha 0.05 (the default) and, in a subfolder, at alpha 0.1; seed 1 at 0.1."""
    folder = tmp_path_factory.mktemp("copies")
    (folder / "sub").mkdir()
    small = {"env": "lqr1d", "algo": "gpomdp", "iterations": 3, "batch": 10, "eval_episodes": 5}
    record_config({**small, "seed": 0}, folder / "a.mcap")
    record_config({**small, "seed": 0, "alpha": 0.1}, folder / "sub" / "b.mcap")
    record_config({**small, "seed": 1, "alpha": 0.1, "convergence_window": 3}, folder / "c.mcap")
    return folder


def test_replay_scalars_labels_gpomdp_runs_as_the_report_does(copies):
    """(`replay.scalars`' settings, documented as the label `gaps report` gives a row, still told
    GPOMDP runs apart by alpha: the report's one row was three groups of a groupby.)"""
    pytest.importorskip("pandas")
    table = replay.scalars(copies)
    assert set(table.settings) == {""}
    (row,) = report(copies).rows
    assert row["settings"] == "" and row["seeds"] == 2


def test_a_left_out_gpomdp_copy_made_with_other_gaps_only_settings_says_so(copies, tmp_path):
    """(The note called sub/b.mcap "the same run (settings and seed)" as a.mcap, though its record
    says alpha=0.1 and a.mcap's 0.05: it now names what differs and that GPOMDP does not use it.)"""
    result = report(copies, out=tmp_path / "out")
    assert result.duplicates == [(str(copies / "sub" / "b.mcap"), str(copies / "a.mcap"))]
    text = (tmp_path / "out" / "report.md").read_text()
    assert (f"- **Left out:** `{copies / 'sub' / 'b.mcap'}`: the same run (settings and seed) as `{copies / 'a.mcap'}` "
            "(it differs only in settings GPOMDP does not use: alpha=0.1, not 0.05)") in text


def test_a_left_out_copy_of_equal_settings_has_no_such_clause(tmp_path):
    small = {"env": "lqr1d", "algo": "gpomdp", "iterations": 2, "batch": 10, "eval_episodes": 5, "seed": 0}
    (tmp_path / "sub").mkdir()
    record_config(small, tmp_path / "a.mcap")
    record_config(small, tmp_path / "sub" / "a.mcap")
    report(tmp_path)
    line = next(x for x in (tmp_path / "report.md").read_text().splitlines() if x.startswith("- **Left out:**"))
    assert line.endswith(f"the same run (settings and seed) as `{tmp_path / 'a.mcap'}`")


def test_gaps_report_says_it_on_stderr_too(copies, tmp_path, capsys):
    from replay.cli import main  # noqa: PLC0415

    assert main(["report", str(copies), "--out", str(tmp_path / "cli")]) == 0
    assert (f"gaps report: left out {copies / 'sub' / 'b.mcap'}: the same run (settings and seed) as {copies / 'a.mcap'} "
            "(it differs only in settings GPOMDP does not use: alpha=0.1, not 0.05)") in capsys.readouterr().err


def _git_checkout(tmp_path, monkeypatch):
    """A committed checkout whose `gaps` package git_state() takes for its own."""
    import shutil
    import subprocess

    import gaps

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    checkout = tmp_path / "checkout"
    (checkout / "gaps").mkdir(parents=True)
    (checkout / "gaps" / "__init__.py").write_text("")
    for command in (["init", "-q"], ["add", "gaps"],
                    ["-c", "user.email=t@t", "-c", "user.name=t", "commit", "-q", "-m", "code"]):
        subprocess.run(["git", "-C", str(checkout), *command], check=True, capture_output=True)
    monkeypatch.setattr(gaps, "__file__", str(checkout / "gaps" / "__init__.py"))
    return checkout


def test_a_record_written_into_the_checkout_does_not_make_the_next_run_dirty(tmp_path, monkeypatch):
    """(git_dirty counted untracked files: the records of `gaps sweep --out runs/` run from the checkout
    (docs/experiments.md), and its sweep.json, made every later run of it "with uncommitted changes",
    which report.md now says means "their code is not their commit's".)"""
    from recorders.mcap_recorder import git_state

    checkout = _git_checkout(tmp_path, monkeypatch)
    assert git_state()["git_dirty"] == "false"
    (checkout / "runs").mkdir()
    (checkout / "runs" / "sweep.json").write_text("{}")
    (checkout / "runs" / "lqr1d-gaps-seed0.mcap").write_bytes(b"")
    assert git_state()["git_dirty"] == "false"
    (checkout / "gaps" / "__init__.py").write_text("changed = True\n")  # (a change to the code is one)
    assert git_state()["git_dirty"] == "true"


def test_a_failed_git_status_is_no_clean_tree(tmp_path, monkeypatch):
    """(A `git status` that failed printed nothing, and nothing was read as "no changes": "false".)"""
    import subprocess

    import recorders.mcap_recorder as mcap_recorder

    _git_checkout(tmp_path, monkeypatch)
    real = subprocess.run

    def status_fails(args, **kwargs):
        if "status" in args:
            return subprocess.CompletedProcess(args, 128, "", "fatal: index file corrupt\n")
        return real(args, **kwargs)

    monkeypatch.setattr(mcap_recorder.subprocess, "run", status_fails)
    state = mcap_recorder.git_state()
    assert state["git_commit"] and state["git_dirty"] == "unknown (git status failed)"


def test_of_two_copies_the_one_with_the_larger_evaluation_is_kept(tmp_path):
    """(Copies that differ only in eval_episodes are one run; the kept one was the one nearest the
    top of the folder, whatever its evaluation: a 20-episode J could stand for a 2000-episode one.)"""
    small = {"env": "lqr1d", "algo": "gpomdp", "iterations": 5, "seed": 0}
    (tmp_path / "deeper").mkdir()
    record_config({**small, "eval_episodes": 20}, tmp_path / "a.mcap")
    record_config({**small, "eval_episodes": 2000}, tmp_path / "deeper" / "a.mcap")
    result = report(tmp_path)
    (row,) = result.rows
    assert row["eval_episodes"] == [2000]
    assert result.duplicates == [(str(tmp_path / "a.mcap"), str(tmp_path / "deeper" / "a.mcap"))]
