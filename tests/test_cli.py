"""The `gaps` command line: help, a short run, and bad input (one line, exit code 2)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

import replay
from gaps import Config
from gaps.envs import make_env
from gaps.lqr_exact import expected_return
from replay.cli import main

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # recordings/ default output lands here, not in the checkout


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, timeout=120, env=env)


def test_help_explains_every_setting(capsys):
    with pytest.raises(SystemExit) as info:
        main(["train", "--help"])
    assert info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # undo argparse's line wrapping
    for f in fields(Config):
        flag = "--" + f.name.replace("_", "-")
        assert flag in out, flag
        assert " ".join(f.metadata["help"].split()[:4]) in out, f"help text of {flag}"
    for flag in ("--out", "--force", "--record-dtype", "--no-record", "--quiet"):
        assert flag in out
    assert "sigma^2 = 0.1" in out


def test_top_level_help_lists_train():
    result = run_cli("--help")
    assert result.returncode == 0 and "train" in result.stdout


def test_short_training_run_prints_progress_and_summary(tmp_path):
    result = run_cli("train", "--env", "lqr1d", "--algo", "gpomdp", "--iterations", "30", "--batch", "20", "--seed", "1",
                     "--eval-episodes", "500", "--out", str(tmp_path / "r"))
    assert result.returncode == 0, result.stderr
    assert "[30/30]" in result.stderr
    with replay.open(tmp_path / "r.mcap") as run:
        ev, K, c = run.evaluation, run.policy_at(iteration=30).K, run.config
    env = make_env("lqr1d")
    printed = dict(re.findall(r"(evaluated J \(500 episodes, 95% CI\)|J of the final policy, exact|J of the best linear "
                              r"policy, exact): (-?[0-9.]+)", result.stdout))
    assert float(printed["evaluated J (500 episodes, 95% CI)"]) == pytest.approx(ev.J, rel=1e-4)
    assert ev.episodes == 500 and ev.iterations == 30
    assert float(printed["J of the final policy, exact"]) == pytest.approx(expected_return(env, K, c.sigma, c.horizon, c.gamma), rel=1e-4)
    assert float(printed["J of the best linear policy, exact"]) == pytest.approx(-14.0463, abs=1e-3)


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--batch", "1"],
        ["train", "--horizon", "0"],
        ["train", "--sigma", "0"],
        ["train", "--alpha", "1.5"],
        ["train", "--env", "cartpole"],
        ["train", "--algo", "ppo"],
        ["train", "--step-size", "-1"],
        ["train", "--batch", "ten"],
        ["train", "--no-such-flag"],
        ["train", "--env", "two-state", "--algo", "gpomdp"],
        ["fly"],
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(args):
    result = run_cli(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], result.stderr
    if args[0] == "train":  # the hint names the subcommand's own help
        assert lines[0].endswith("(see gaps train --help)"), lines[0]
    assert "Traceback" not in result.stderr
    assert result.stdout == ""
    assert list(Path.cwd().iterdir()) == []  # nothing written


def test_divergence_exits_nonzero_naming_the_iteration():
    result = run_cli("train", "--algo", "gpomdp", "--optimizer", "constant", "--step-size", "1e6",
                     "--iterations", "50", "--quiet")
    assert result.returncode == 1
    assert re.search(r"diverged: iteration \d+: non-finite", result.stderr) and "Traceback" not in result.stderr
