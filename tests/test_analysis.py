"""Working with runs as a researcher does (issue 21): a report of chosen records, one tidy table
of many runs, one name per J, figures that stay honest with 2 seeds and readable with 2000, and
the rough edges a new user hit (info of a record being written, --version, did you mean, plurals,
what-if and resume wording, reproduce with train flags, what the analysis extra is for)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import record_run
from scipy import stats

import replay
from gaps import Config, ListRecorder, train
from gaps.events import IterationDone, RunEvaluated
from recorders.mcap_recorder import McapRecorder
from replay import report as report_module
from replay.commands import decision_sentence
from replay.report import read_run, report, summarize
from replay.rounding import Discrepancy, RoundingSummary
from replay.run import MissingPackage

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
LQR2D = REPO / "tests" / "data" / "xmachine" / "lqr2d-gaps-seed1-40.mcap"
SMALL = dict(env="lqr1d", iterations=12, batch=20, eval_episodes=50)


def gaps(*args: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """runs/: lqr1d GAPS seeds 0, 1 (seed 1 in a subfolder) and GPOMDP seeds 0-2; other/: GAPS
    with another sigma. name -> (path, the live events of its training)."""
    root = tmp_path_factory.mktemp("runs")
    (root / "runs" / "sub").mkdir(parents=True)
    (root / "other").mkdir()
    plan = {"runs/gaps-0.mcap": Config(**SMALL, algo="gaps", seed=0),
            "runs/sub/gaps-1.mcap": Config(**SMALL, algo="gaps", seed=1),
            "other/gaps-sigma.mcap": Config(**SMALL, algo="gaps", seed=0, sigma=0.5)}
    for seed in range(3):
        plan[f"runs/gpomdp-{seed}.mcap"] = Config(**SMALL, algo="gpomdp", seed=seed)
    return root, {name: (root / name, record_run(c, root / name)) for name, c in plan.items()}


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


# -- gaps report of chosen runs ------------------------------------------------------------------

def test_report_compares_exactly_the_records_named(runs):
    """`gaps report A.mcap B.mcap --out cmp/` was refused (a folder only): now any mix of files and
    folders, and the report covers exactly what was named."""
    root, made = runs
    done = gaps("report", "runs/gaps-0.mcap", "other/gaps-sigma.mcap", "--out", "cmp", cwd=root)
    assert done.returncode == 0, done.stderr
    doc = json.loads((root / "cmp" / "report.json").read_text())
    assert sorted(r["path"] for r in doc["runs"]) == ["other/gaps-sigma.mcap", "runs/gaps-0.mcap"]
    rows = _rows(root / "cmp" / "report.csv")
    assert sorted(r["settings"] for r in rows) == ["sigma=0.3162", "sigma=0.5"]  # two variants, one seed each
    for row in rows:
        name = "runs/gaps-0.mcap" if row["settings"] == "sigma=0.3162" else "other/gaps-sigma.mcap"
        (evaluation,) = made[name][1].of(RunEvaluated)
        assert row["seeds"] == "1" and float(row["J_mean"]) == pytest.approx(evaluation.J, rel=1e-12)
    assert "cmp/report.md" in done.stdout and not (root / "runs" / "report.md").exists()


def test_report_default_out_is_beside_the_first_input_and_never_the_folders_own(runs, tmp_path):
    root, _ = runs
    assert gaps("report", "runs", cwd=root).returncode == 0  # one folder: its own report, as before
    before = (root / "runs" / "report.md").read_bytes()
    done = gaps("report", "runs/gaps-0.mcap", "runs/sub/gaps-1.mcap", cwd=root)
    assert done.returncode == 0, done.stderr
    out = root / "runs" / "report-gaps-0-and-1-more"
    assert len(json.loads((out / "report.json").read_text())["runs"]) == 2
    assert (root / "runs" / "report.md").read_bytes() == before  # the folder's report is left alone
    single = gaps("report", "runs/gpomdp-2.mcap", cwd=root)
    assert single.returncode == 0 and (root / "runs" / "report-gpomdp-2" / "report.md").is_file()


def test_report_of_folders_and_files_names_records_with_their_folders(runs):
    """The run table showed a record of a subfolder by its bare name; a record named twice (as a
    file and through its folder) is one record."""
    root, _ = runs
    assert gaps("report", "runs", cwd=root).returncode == 0
    table = (root / "runs" / "report.md").read_text().split("## Runs", 1)[1]
    assert "| sub/gaps-1.mcap |" in table and "| gaps-0.mcap |" in table
    done = gaps("report", "runs", "other/gaps-sigma.mcap", "runs/gaps-0.mcap", "--out", "mixed", cwd=root)
    assert done.returncode == 0, done.stderr
    doc = json.loads((root / "mixed" / "report.json").read_text())
    assert len(doc["runs"]) == 6 and doc["duplicates"] == []
    table = (root / "mixed" / "report.md").read_text().split("## Runs", 1)[1]
    assert "| runs/sub/gaps-1.mcap |" in table and "| other/gaps-sigma.mcap |" in table


@pytest.mark.parametrize("args, says", [
    (["nope.mcap"], "nope.mcap does not exist"),
    (["runs/gaps-0.mcap", "--out", "runs/gaps-0.mcap"], "is not a folder"),
])
def test_report_bad_inputs_are_one_line(runs, args, says):
    root, _ = runs
    done = gaps("report", *args, cwd=root)
    assert done.returncode == 2 and says in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


# -- tables of many runs --------------------------------------------------------------------------

def test_scalars_name_the_run_and_replay_scalars_is_one_tidy_table(runs):
    root, made = runs
    with replay.open(made["runs/gaps-0.mcap"][0]) as run:
        frame = run.scalars()
    assert list(frame.columns[:5]) == ["run", "env", "algo", "seed", "iteration"]
    assert set(frame.env) == {"lqr1d"} and set(frame.algo) == {"gaps"} and set(frame.seed) == {0}

    table = replay.scalars([root / "runs", root / "other"], config=["sigma", "step_size"])
    assert len(table) == sum(len(events.of(IterationDone)) for _, events in made.values())
    assert list(table.columns[:7]) == ["run", "env", "algo", "seed", "settings", "sigma", "config_step_size"]
    for name, (path, events) in made.items():
        rows = table[table.run == str(path)]
        J = [e.J for e in events.of(IterationDone)]
        assert rows.J.tolist() == J and rows.iteration.tolist() == list(range(len(J)))
        c = events.events[0].config
        assert set(rows.seed) == {c.seed} and set(rows.sigma) == {c.sigma}
        assert set(rows.settings) == ({f"sigma={c.sigma:.4g}"} if c.algo == "gaps" else {""})
    # the report's batch J (last 10) of each run, from the tidy table
    report(root / "runs", out=root / "tidy-check")
    per_run = table.groupby("run").J.apply(lambda J: J.iloc[-10:].mean())
    for r in json.loads((root / "tidy-check" / "report.json").read_text())["runs"]:
        assert per_run[r["path"]] == pytest.approx(r["J_last10"], rel=1e-12)


def test_open_many_holds_one_file_at_a_time(runs):
    root, made = runs
    fds = len(os.listdir("/proc/self/fd"))
    seen = []
    for run in replay.open_many([root / "runs", root / "other" / "gaps-sigma.mcap"]):
        seen.append((run.path.name, run.batch_J()))
        assert len(os.listdir("/proc/self/fd")) <= fds + 2
    assert len(seen) == len(made) and len(os.listdir("/proc/self/fd")) == fds
    with pytest.raises(replay.many.NoRecords, match="missing"):
        list(replay.open_many(root / "missing"))


def _without(*modules: str) -> str:
    """Python source that makes `import MODULE` fail for `modules`, as if they were not installed."""
    return ("import sys\n"
            "class Absent:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            f"        if name.split('.')[0] in {modules!r}:\n"
            "            raise ImportError(f'No module named {name!r}')\n"
            "sys.meta_path.insert(0, Absent())\n")


def test_without_pandas_or_pyarrow_one_line_says_what_to_install(tmp_path):
    code = _without("pandas") + (
        "import replay\n"
        "try:\n"
        f"    replay.open({str(SAMPLE)!r}).scalars()\n"
        "except ImportError as e:\n"
        "    print(type(e).__name__, e)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.stdout.startswith("MissingPackage Run.scalars() needs pandas") and "[analysis]" in done.stdout
    assert "run.series()" in done.stdout, done.stdout + done.stderr
    for blocked, flag, says in (("pandas", "--csv", "gaps replay export needs pandas"),
                                ("pyarrow", "--parquet", "--parquet needs pyarrow")):
        cli = _without(blocked) + "from replay.cli import main\nsys.exit(main(sys.argv[1:]))\n"
        target = tmp_path / f"t-{blocked}"
        done = subprocess.run([sys.executable, "-c", cli, "replay", "export", str(SAMPLE), flag, str(target)],
                              capture_output=True, text=True, cwd=REPO, timeout=120)
        assert done.returncode == 2 and says in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and "pip install 'gaps-toolkit[analysis]'" in done.stderr
        assert not target.exists()
    assert issubclass(MissingPackage, ImportError)


def test_export_help_lists_the_columns_in_the_files_order(tmp_path):
    text = " ".join(gaps("replay", "export", "--help").stdout.split())
    assert gaps("replay", "export", str(SAMPLE), "--csv", str(tmp_path / "s.csv")).returncode == 0
    header = (tmp_path / "s.csv").read_text().splitlines()[0].split(",")
    assert f"({', '.join(header)}:" in text


# -- one name per J --------------------------------------------------------------------------------

def test_info_names_batch_J_and_evaluated_J_apart():
    """info printed the last batch's J, unformatted, as "final J"; the report's "final J" was the
    evaluation. Now: batch J (last 10) and evaluated J with its CI, both in --json."""
    with replay.open(SAMPLE) as run:
        J = run.J
        ev = run.evaluation
        with pytest.warns(DeprecationWarning, match="batch_J"):
            assert run.final_J == J[-1] == run.batch_J(last=1)
        assert run.batch_J() == pytest.approx(float(np.mean(J[-10:])), rel=1e-15)
    text = gaps("replay", "info", str(SAMPLE)).stdout
    assert f"batch J (last 10): {np.mean(J[-10:]):.2f}" in text and "final J" not in text
    assert (f"evaluated J ({ev.episodes} episodes, 95% CI): {ev.J:.2f} [{ev.ci95_low:.2f}, {ev.ci95_high:.2f}]"
            in text), text
    doc = json.loads(gaps("replay", "info", str(SAMPLE), "--json").stdout)
    assert "final_J" not in doc and doc["batch_J_last10"] == pytest.approx(np.mean(J[-10:]), rel=1e-15)
    assert doc["evaluation"] == {"mean": ev.J, "ci_low": ev.ci95_low, "ci_high": ev.ci95_high, "episodes": ev.episodes,
                                 "stderr": ev.J_stderr, "after_iterations": ev.iterations}


def test_info_of_a_record_being_written_says_so(tmp_path):
    """`gaps replay info` on a record another process is writing said "CUT SHORT ... (EndOfFile)"."""
    live = ListRecorder()
    train(Config(**SMALL, algo="gaps", seed=0), live)
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, command_line=["test"])
    done = 0
    for e in live.events:
        rec.record(e)
        done += isinstance(e, IterationDone)
        if done == 5:
            break
    rec.sync()
    try:
        text = gaps("replay", "info", str(path)).stdout
        assert "file: being written (iteration 5 so far)" in text and "CUT SHORT" not in text, text
        assert json.loads(gaps("replay", "info", str(path), "--json").stdout)["being_written"] is True
        copy = tmp_path / "copy.mcap"  # the same bytes, nobody writing them: cut short
        copy.write_bytes(path.read_bytes())
        assert "CUT SHORT" in gaps("replay", "info", str(copy)).stdout
    finally:
        rec.close()
    assert "being written" not in gaps("replay", "info", str(path)).stdout


# -- figures ----------------------------------------------------------------------------------------

@pytest.fixture
def kept_figures(monkeypatch):
    """The report's figures stay open (plt.close is a no-op) so that the test can look inside them."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    plt.close("all")
    monkeypatch.setattr(plt, "close", lambda fig=None: None)
    yield plt
    monkeypatch.undo()
    plt.close("all")


def _figure(plt, starts: str):
    (fig,) = [plt.figure(n) for n in plt.get_fignums()
              if any(ax.get_title().startswith(starts) for ax in plt.figure(n).axes)
              or (plt.figure(n)._suptitle is not None and plt.figure(n)._suptitle.get_text().startswith(starts))]
    return fig


def test_learning_band_needs_3_seeds_else_each_seeds_curve(runs, kept_figures):
    """With 2 seeds the t-interval (1 degree of freedom) reached J = +40 on LQR, where returns
    cannot be positive: 2 seeds now show their own curves; 3 seeds a 95% t-band."""
    root, made = runs
    report(root / "runs", out=root / "band")
    ax = _figure(kept_figures, "lqr1d: learning curves").axes[0]
    bands = [c for c in ax.collections if type(c).__name__ in ("PolyCollection", "FillBetweenPolyCollection")]
    assert len(bands) == 1  # gpomdp's 3 seeds; none for gaps' 2
    curves = np.array([[e.J for e in made[f"runs/gpomdp-{s}.mcap"][1].of(IterationDone)] for s in range(3)])
    half = stats.t.ppf(0.975, 2) * curves.std(axis=0, ddof=1) / math.sqrt(3)
    y = bands[0].get_paths()[0].vertices[:, 1]
    assert y.max() == pytest.approx((curves.mean(axis=0) + half).max(), rel=1e-9)
    assert y.min() == pytest.approx((curves.mean(axis=0) - half).min(), rel=1e-9)
    gaps_red = [line for line in ax.lines if line.get_color() == "tab:red" and line.get_linewidth() == 0.7]
    own = sorted(tuple(e.J for e in made[name][1].of(IterationDone)) for name in ("runs/gaps-0.mcap", "runs/sub/gaps-1.mcap"))
    assert sorted(tuple(line.get_ydata()) for line in gaps_red) == own
    assert max(max(line.get_ydata()) for line in ax.lines if len(line.get_ydata()) > 2) < 0  # LQR: J <= 0


def test_thousands_of_runs_give_readable_figures_and_no_warning(kept_figures):
    """2,000 runs: a 1,000-entry legend and a matplotlib warning; 2-D partitions one panel per seed."""
    base = read_run(SAMPLE)
    rng = np.random.default_rng(0)
    many = [dataclasses.replace(base, path=f"x/{algo}-{seed}.mcap", algo=algo, seed=seed,
                                curve=(np.array(base.curve) + rng.normal(0, 1, len(base.curve))).tolist(),
                                config={**base.config, "algo": algo, "seed": seed},
                                policy=base.policy if algo == "gaps" else {"K": [[-0.5]]})
            for algo in ("gaps", "gpomdp") for seed in range(1000)]
    plane = read_run(LQR2D)
    many += [dataclasses.replace(plane, path=f"y/{seed}.mcap", seed=seed, config={**plane.config, "seed": seed})
             for seed in range(30)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        images = report_module.draw_figures(many, summarize(many, False), False)
    assert sorted(images) == ["final-J.png", "learning-lqr1d.png", "learning-lqr2d.png", "partitions-lqr1d.png",
                              "partitions-lqr2d.png"]
    plt = kept_figures
    for n in plt.get_fignums():
        for ax in plt.figure(n).axes:
            legend = ax.get_legend()
            assert legend is None or len(legend.get_texts()) <= report_module.LEGEND_ENTRIES + 1
    one_d = _figure(plt, "lqr1d: final GAPS policies").axes[0]
    assert [t.get_text() for t in one_d.get_legend().get_texts()] == ["1000 seeds, one faint line each"]
    two_d = _figure(plt, "lqr2d: final GAPS partitions")
    panels = [ax for ax in two_d.axes if ax.get_title().startswith("seed ")]
    assert len(panels) == report_module.PANELS and "the 20 lowest of 30 seeds" in two_d._suptitle.get_text()


# -- the rough edges ----------------------------------------------------------------------------------

def test_version():
    done = gaps("--version")
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert done.returncode == 0 and done.stdout.startswith("gaps-toolkit 0.1.0 (")
    assert (commit[:12] in done.stdout) if commit else ("not a git checkout" in done.stdout)


@pytest.mark.parametrize("args, meant", [
    (["train", "--algo", "gap"], "gaps"),
    (["train", "--env", "lqr1", "--iterations", "1"], "lqr1d"),
    (["train", "--env", "HalfCheeta", "--iterations", "1"], "halfcheetah"),
    (["train", "--split-test", "angle"], "angles"),
    (["trian"], "train"),
    (["replay", "infp", "x"], "info"),
    (["sweep", "--env", "lqr1d", "--algo", "gpmdp", "--out", "D"], "gpomdp"),
    (["sweep", "--env", "minigof", "--out", "D"], "minigolf"),
    (["reproduce", "table1", "--envs", "minigof"], "minigolf"),
    (["train", "--env", "zzz"], None),
])
def test_a_mistyped_name_gets_the_nearest_one(args, meant, tmp_path):
    done = gaps(*args, cwd=tmp_path)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert (f"did you mean {meant!r}?" in done.stderr) if meant else ("did you mean" not in done.stderr), done.stderr
    assert list(tmp_path.iterdir()) == []


def test_plurals():
    with replay.open(SAMPLE) as run:
        first = run.epochs[0].partition
        assert repr(first).startswith("Partition(1 region of a 1-D state")
        assert repr(run.policy_at(iteration=0)).startswith("PiecewisePolicy(1 region of a 1-D state")
    d = Discrepancy(iteration=3, what="/split/search", path="search 0.found", kind="decision", detail="True vs False")
    assert "decisions: 1 differs (first: iteration 3" in RoundingSummary(decisions=[d]).sentence()
    assert "decisions: 2 differ (first" in RoundingSummary(decisions=[d, d]).sentence()


def test_sweep_and_report_lines_count_in_the_singular(tmp_path):
    done = gaps("sweep", "--env", "lqr1d", "--algo", "gpomdp", "--seeds", "1", "--iterations", "2", "--batch", "10",
                "--eval-episodes", "20", "--workers", "1", "--no-rerun", "--out", str(tmp_path / "s"))
    assert done.returncode == 0, done.stderr
    assert "gaps sweep: 1 run (0 already complete), local executor, 1 worker;" in done.stderr
    assert ", 1 parameter, 0 splits," in done.stderr and "evaluated J " in done.stderr, done.stderr
    shown = gaps("report", str(tmp_path / "s"))
    assert shown.returncode == 0 and "gaps report: 1 record, 1 row:" in shown.stdout, shown.stdout


@pytest.mark.parametrize("recorded, what_if, moves, says", [
    (1.25, None, False, "decision flips: yes: no split would be made"),
    (None, 0.5, False, "decision flips: yes: a split would be made at 0.5"),
    (None, None, False, "decision flips: no: no split either way"),
    (1.25, 0.5, True, "decision flips: no (a split either way); threshold moves: 1.25 -> 0.5"),
    (1.25, 1.25, False, "decision flips: no; threshold moves: no (the same split, at 1.25)"),
])
def test_whatif_says_what_would_be_decided(recorded, what_if, moves, says):
    d = {"recorded": {"chosen_threshold": recorded}, "what_if": {"chosen_threshold": what_if}, "threshold_moves": moves}
    assert decision_sentence(d) == says


def test_whatif_that_makes_no_split_says_so():
    done = gaps("replay", "whatif", str(SAMPLE), "--search", "1", "--alpha", "0.001")
    assert done.returncode == 0 and "decision flips: yes: no split would be made" in done.stdout, done.stdout


@pytest.mark.parametrize("iterations, code, says", [
    ("29", 2, "already holds 30 iterations, more than the 29 asked for"),
    ("0", 2, "--iterations must be >= 1; got 0"),
    ("-5", 2, "--iterations must be >= 1; got -5"),
    ("30", 0, "is complete (30 iterations); nothing to do"),
])
def test_resume_says_when_the_record_already_has_more(iterations, code, says, tmp_path):
    path = tmp_path / "s.mcap"
    path.write_bytes(SAMPLE.read_bytes())
    done = gaps("resume", str(path), "--iterations", iterations, "--no-rerun")
    assert done.returncode == code and says in done.stdout + done.stderr, (done.stdout, done.stderr)
    assert path.read_bytes() == SAMPLE.read_bytes() and sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]


def test_reproduce_takes_the_train_flags_for_a_smoke_run(tmp_path):
    done = gaps("reproduce", "table1", "--envs", "lqr1d", "--seeds", "1", "--iterations", "3", "--batch", "10",
                "--eval-episodes", "20", "--no-rerun", "--workers", "1", "--out", str(tmp_path / "t"))
    assert done.returncode == 0, done.stderr
    assert "--iterations 3 --batch 10 --eval-episodes 20: not the paper's settings" in done.stderr
    runs = json.loads((tmp_path / "t" / "sweep.json").read_text())["runs"]
    assert sorted(r["name"] for r in runs) == ["lqr1d-gaps-seed0", "lqr1d-gpomdp-seed0"]
    assert {(r["config"]["iterations"], r["config"]["batch"], r["config"]["eval_episodes"]) for r in runs} == {(3, 10, 20)}
    assert "| paper J |" in (tmp_path / "t" / "report.md").read_text()


def test_view_without_a_display_says_so_before_rebuilding_anything(tmp_path, monkeypatch, capsys):
    import recorders.rerun_view as rerun_view

    record = tmp_path / "run.mcap"
    record.write_bytes(SAMPLE.read_bytes())  # (no .rrd beside it: a view would have to be built)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    def no_rebuild(*args, **kwargs):
        raise AssertionError("the view was rebuilt for a viewer that cannot open")

    monkeypatch.setattr(rerun_view, "to_rerun", no_rebuild)
    assert rerun_view.view(record) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--web" in err and err.count("\n") == 1


def test_a_view_built_because_no_rrd_is_beside_the_record_says_so(tmp_path):
    from recorders.rerun_view import resolve_rrd

    record = tmp_path / "run.mcap"
    record.write_bytes(SAMPLE.read_bytes())
    notes: list[str] = []
    (tmp_path / "scratch-dir").mkdir()
    built = resolve_rrd(record, tmp_path / "scratch-dir", notes)
    assert built.is_file() and built.parent == tmp_path / "scratch-dir"
    assert notes == [f"{record} has no .rrd beside it; showing a view built from the record"]


def test_view_stopped_by_sigterm_leaves_no_scratch_folder(tmp_path):
    """gaps view --web of a record without .rrd builds the view into /tmp/gaps-view-*; SIGTERM
    (a closed session, a scheduler) stops the servers and removes the folder, as Ctrl-C does."""
    import signal
    import time

    from recorders.rerun_view import _free_port

    record = tmp_path / "run.mcap"
    record.write_bytes(SAMPLE.read_bytes())
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    process = subprocess.Popen([sys.executable, "-m", "replay.cli", "view", str(record), "--web",
                                "--port", str(_free_port(0)), "--data-port", str(_free_port(0))],
                               stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, start_new_session=True,
                               env={**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(scratch)})
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = process.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "serving" in line:
                break
        assert any("serving" in x for x in lines), lines
        assert [p.name[:10] for p in scratch.iterdir()] == ["gaps-view-"]
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 130
        assert list(scratch.iterdir()) == []
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        process.stderr.close()


def test_the_final_j_figure_wraps_its_panels_and_each_j_star_says_its_sigma(kept_figures, monkeypatch):
    """Table 1's six environments made one 3,800-pixel row of panels; two dashed J* lines of one
    environment (one per sigma) had legends that did not say which was which."""
    monkeypatch.setattr(report_module, "FIGURE_WIDTH", 3.0)  # room for one environment per line
    runs = [dataclasses.replace(r, path=f"{tag}/{r.env}-{seed}.mcap", seed=seed,
                                config={**r.config, "seed": seed, "sigma": sigma})
            for r in (read_run(SAMPLE), read_run(LQR2D))
            for tag, sigma in (("a", 0.1), ("b", 0.5)) for seed in range(2)]
    images = report_module.draw_figures(runs, summarize(runs, False), False)
    assert "final-J.png" in images
    plt = kept_figures
    final = _figure(plt, "evaluated J per seed")
    panels = {ax.get_title(): ax for ax in final.axes}
    assert set(panels) == {"lqr1d", "lqr2d"}
    final.canvas.draw()
    below = panels["lqr2d"].get_window_extent().y1 < panels["lqr1d"].get_window_extent().y0  # (pixels, y up)
    assert below, "the second environment's panel is beside the first, not on a line below it"
    width, height = final.get_size_inches()
    assert width < 3.0 + 1.0 < height
    for env in ("lqr1d", "lqr2d"):
        legend = [t.get_text() for t in _figure(plt, f"{env}: learning curves").axes[0].get_legend().get_texts()]
        stars = [text for text in legend if text.startswith("exact best linear J*")]
        assert len(stars) == 2 and {s.rsplit("(", 1)[1] for s in stars} == {"σ = 0.1)", "σ = 0.5)"}, stars
