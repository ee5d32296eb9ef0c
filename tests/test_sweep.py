"""gaps sweep and gaps report: many runs, records checked against single runs, a report whose
every number is re-derived here from the records with independent code."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_identical
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy import stats

from gaps import Config, train
from gaps.train import TrainingDiverged
from recorders.mcap_recorder import McapRecorder
import replay.sweep as sweep_module
from replay.report import report
from replay.run import open_run
from replay.sweep import RecordOptions, SweepError, parse_seeds, plan, projected_bytes, sweep

REPO = Path(__file__).resolve().parent.parent
SETTINGS = {"iterations": 30, "eval_episodes": 300, "batch": 40}
ENVS, ALGOS, SEEDS = ["lqr1d", "minigolf"], ["gaps", "gpomdp"], [0, 1]
NO_RERUN = RecordOptions(rerun=False)


# How long a sweep may take before a test calls it hung: a guard, not a speed target (on 2 loaded
# cores the killed-worker sweep below took over 240 s; alone it takes well under a minute).
HANG_GUARD_S = 900


def cli(*args, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, env=env,
                          timeout=HANG_GUARD_S, **kw)


def reference(config: Config, path: Path) -> Path:
    rec = McapRecorder(path, command_line=["test"])
    try:
        train(config, rec)
    finally:
        rec.close()
    return path


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    specs = plan(ENVS, ALGOS, SEEDS, SETTINGS, out)
    result = sweep(specs, out, workers=2, options=NO_RERUN, command_line=["gaps", "sweep", "test"], quiet=True)
    return out, specs, result


def test_seeds_parse_as_documented():
    assert parse_seeds("5") == [0, 1, 2, 3, 4] and parse_seeds("3-7") == [3, 4, 5, 6, 7]
    assert parse_seeds("0,4,9") == [0, 4, 9]
    for bad in ("0", "-1", "7-3", "a", "1,1", ""):
        with pytest.raises(SweepError):
            parse_seeds(bad)


@pytest.mark.parametrize("text", ["10" + "0" * 11, "0-" + "9" * 12, "5-" + "9" * 12])
def test_a_huge_seed_count_is_refused_before_the_list_is_built(text):
    """(a count of 10^12 used to build the list first: a MemoryError traceback, or all the memory)"""
    with pytest.raises(SweepError, match="at most 10000 seeds"):
        parse_seeds(text)


def test_sweep_records_equal_single_runs_and_sweep_json(swept, tmp_path):
    out, specs, result = swept
    assert [r.status for r in result.runs] == ["done"] * 8 and not result.interrupted
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["command_line"] == "gaps sweep test" and doc["counts"]["done"] == 8
    by_name = {r["name"]: r for r in doc["runs"]}
    for spec in specs:
        entry = by_name[spec.name]
        assert entry["status"] == "done" and Config.from_dict(entry["config"]) == spec.config
        assert entry["wall_time_s"] > 0 and entry["params"] >= 1
        assert_identical(spec.path, reference(spec.config, tmp_path / f"{spec.name}.mcap"))


def test_running_again_skips_and_other_settings_are_refused(swept):
    out, specs, _ = swept
    stamps = {s.path: s.path.stat().st_mtime_ns for s in specs}
    again = sweep(specs, out, workers=2, options=NO_RERUN, quiet=True)
    assert all(r.status == "done" for r in again.runs)
    assert {s.path: s.path.stat().st_mtime_ns for s in specs} == stamps  # nothing was rewritten
    other = plan(["lqr1d"], ["gaps"], [0], {**SETTINGS, "alpha": 0.1}, out)
    with pytest.raises(SweepError, match="lqr1d-gaps-seed0.mcap exists with other settings.*alpha"):
        sweep(other, out, workers=1, options=NO_RERUN, quiet=True)
    assert {s.path: s.path.stat().st_mtime_ns for s in specs} == stamps


def test_an_incomplete_record_is_continued(swept, tmp_path):
    out, specs, _ = swept
    spec = next(s for s in specs if s.config.env == "minigolf" and s.config.algo == "gaps")
    folder = tmp_path / "partial"
    folder.mkdir()
    cut = folder / spec.path.name
    data = spec.path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    specs_here = plan(["minigolf"], ["gaps"], [spec.config.seed], SETTINGS, folder)
    result = sweep(specs_here, folder, workers=1, options=NO_RERUN, quiet=True)
    assert result.runs[0].status == "done" and result.runs[0].summary["resumed"]
    assert_identical(cut, spec.path)


def _foreign_mcap(path: Path) -> Path:
    """A valid MCAP file of another program."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="another program")
        channel = w.register_channel("/camera", "json", w.register_schema("s", "jsonschema", b"{}"))
        for i in range(5):
            w.add_message(channel, i, b'{"a": 1}', i)
        w.finish()
    return path


def _damaged_partial(spec, tmp_path: Path) -> bytes:
    """The bytes of spec's record cut at its 10th iteration, with a flipped byte in its 5th."""
    full = reference(spec.config, tmp_path / "full.mcap").read_bytes()
    with open(tmp_path / "full.mcap", "rb") as f:
        chunks = {c.message_start_time: c for c in make_reader(f).get_summary().chunk_indexes}
    damaged = bytearray(full[: chunks[sweep_module.log_time(10)].chunk_start_offset])
    inside = chunks[sweep_module.log_time(5)]
    damaged[inside.chunk_start_offset + inside.chunk_length // 2] ^= 0xFF
    return bytes(damaged)


@pytest.mark.parametrize("what", ["foreign", "damaged", "damaged text", "diverged"])
def test_a_record_that_cannot_be_continued_is_not_overwritten(what, tmp_path):
    """A foreign MCAP file, a damaged record, a diverged run at a run's path: the run fails with
    a line naming the file and --force, and the file stays as it was (they used to be replaced
    by a fresh run, silently); --force re-runs it."""
    settings = {"iterations": 20, "eval_episodes": 0, "batch": 20}
    if what == "diverged":
        settings = {"iterations": 50, "eval_episodes": 0, "step_size": 1e6, "optimizer": "constant"}
    (spec,) = plan(["lqr1d"], ["gpomdp" if what == "diverged" else "gaps"], [0], settings, tmp_path)
    if what == "foreign":
        _foreign_mcap(spec.path)
    elif what == "damaged":
        spec.path.write_bytes(_damaged_partial(spec, tmp_path))
    elif what == "damaged text":  # a flipped byte in the second metadata record (no CRC covers it), then a cut
        data = bytearray(reference(spec.config, tmp_path / "full.mcap").read_bytes()[:-5000])
        data[data.index(b"gaps.versions")] = 0xFF
        spec.path.write_bytes(bytes(data))
    else:
        with pytest.raises(TrainingDiverged), np.errstate(all="ignore"):
            reference(spec.config, spec.path)
    before = spec.path.read_bytes()
    outcome = sweep_module.run_one(spec.as_dict(), sweep_module.asdict(NO_RERUN), ["test"])
    assert outcome["status"] == "failed" and spec.path.name in outcome["error"] and "--force" in outcome["error"]
    assert spec.path.read_bytes() == before
    result = sweep([spec], tmp_path, workers=1, options=NO_RERUN, quiet=True)
    assert result.runs[0].status == "failed" and spec.path.read_bytes() == before
    (entry,) = json.loads((tmp_path / "sweep.json").read_text())["runs"]
    assert entry["status"] == "failed" and "--force" in entry["error"]
    forced = sweep_module.run_one(spec.as_dict(), sweep_module.asdict(NO_RERUN), ["test"], force=True)
    if what == "diverged":  # (it diverges again)
        assert forced["status"] == "failed" and "TrainingDiverged" in forced["error"]
    else:
        assert forced["status"] == "done" and forced["iterations"] == 20
        assert_identical(spec.path, reference(spec.config, tmp_path / "ref.mcap"))


def test_a_record_cut_before_its_run_began_is_started_afresh(tmp_path):
    (spec,) = plan(["lqr1d"], ["gaps"], [0], {"iterations": 20, "eval_episodes": 0, "batch": 20}, tmp_path)
    full = reference(spec.config, tmp_path / "full.mcap")
    with open(full, "rb") as f:
        first = min(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    spec.path.write_bytes(full.read_bytes()[: first + 20])  # the metadata, and a cut inside the run's start
    outcome = sweep_module.run_one(spec.as_dict(), sweep_module.asdict(NO_RERUN), ["test"])
    assert outcome["status"] == "done" and not outcome["resumed"]
    assert_identical(spec.path, full)


def test_a_record_with_damaged_text_is_a_recording_error(swept, tmp_path):
    """A flipped byte in a metadata string (not under any CRC) of a record cut short made the
    reader raise UnicodeDecodeError, and `gaps sweep` print its traceback."""
    from recorders.mcap_reader import RecordingError, read_recording

    out, specs, _ = swept
    data = bytearray(specs[0].path.read_bytes()[:-5000])  # cut short: read front to back
    data[data.index(b"gaps.run")] = 0xFF
    folder = tmp_path / "d"
    folder.mkdir()
    (spec,) = plan([specs[0].config.env], [specs[0].config.algo], [specs[0].config.seed], SETTINGS, folder)
    spec.path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=spec.path.name):
        read_recording(spec.path)
    assert sweep_module.existing(spec).state == "incomplete"


def _independent_rows(folder: Path) -> dict:
    """(env, algo) -> final J per seed, straight from each record's /run/evaluation, decoded with
    mcap's own protobuf decoder (not this project's reader)."""
    rows: dict = {}
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            config = json.loads({m.name: m.metadata for m in reader.iter_metadata()}["gaps.run"]["config_json"])
            (evaluation,) = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/run/evaluation"])]
            J = [m.J for _, _, _, m in reader.iter_decoded_messages(topics=["/iteration/scalars"])]
        rows.setdefault((config["env"], config["algo"]), []).append((evaluation.J, float(np.mean(J[-10:]))))
    return rows


def test_report_numbers_are_those_of_the_records(swept):
    out, _, _ = swept
    result = report(out, paper=True, command_line="gaps report test")
    with open(out / "report.csv") as f:
        table = {(r["env"], r["algo"]): r for r in csv.DictReader(f)}
    assert set(table) == {(e, a) for e in ENVS for a in ALGOS}
    for key, values in _independent_rows(out).items():
        row = table[key]
        for column, k in (("J", 0), ("J_last10", 1)):
            x = np.array([v[k] for v in values])
            half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
            assert float(row[f"{column}_mean"]) == pytest.approx(x.mean(), rel=1e-12)
            assert float(row[f"{column}_ci_low"]) == pytest.approx(x.mean() - half, rel=1e-12)
            assert float(row[f"{column}_ci_high"]) == pytest.approx(x.mean() + half, rel=1e-12)
        assert int(row["seeds"]) == 2
    assert table[("lqr1d", "gaps")]["paper_J"] == "-15.3" and table[("minigolf", "gpomdp")]["paper_d"] == "1"
    assert float(table[("lqr1d", "gpomdp")]["J_star_exact"]) == pytest.approx(-14.0463, abs=1e-3)
    assert float(table[("lqr1d", "gpomdp")]["params_mean"]) == 1.0
    doc = json.loads((out / "report.json").read_text())
    assert len(doc["runs"]) == 8 and all(r["final_J"] is not None for r in doc["runs"])
    for figure in doc["figures"]:
        assert (out / figure).stat().st_size > 10_000  # a drawn PNG
    assert {Path(f).name for f in doc["figures"]} >= {"learning-lqr1d.png", "learning-minigolf.png", "final-J.png",
                                                      "partitions-lqr1d.png"}
    md = (out / "report.md").read_text()
    assert "| lqr1d | gaps | 2 |" in md and "Paper values" in md and result.unreadable == []


def test_report_keeps_runs_of_other_settings_apart_and_counts_a_copy_once(swept, tmp_path):
    """Records of one (env, algo) made with other settings are other rows, named by the settings
    that differ; a copy of a record (a backup folder) is named and left out. Both used to be
    pooled into one row: a mean over different experiments, and a seed counted twice."""
    out, specs, _ = swept
    folder = tmp_path / "mixed"
    (folder / "backup").mkdir(parents=True)
    ours = [s for s in specs if s.config.env == "lqr1d" and s.config.algo == "gaps"]
    for s in ours:
        (folder / s.path.name).write_bytes(s.path.read_bytes())
    (folder / "backup" / ours[0].path.name).write_bytes(ours[0].path.read_bytes())
    other = Config(**{**ours[0].config.to_dict(), "seed": 7, "iterations": 12, "sigma": 0.5})
    reference(other, folder / "lqr1d-gaps-seed7.mcap")
    done = cli("report", str(folder))
    assert done.returncode == 0, done.stderr
    assert f"left out {folder / 'backup' / ours[0].path.name}: the same run" in done.stderr
    table = {(r["env"], r["algo"], r["settings"]): r for r in csv.DictReader(open(folder / "report.csv"))}
    assert set(table) == {("lqr1d", "gaps", "iterations=30, sigma=0.3162"), ("lqr1d", "gaps", "iterations=12, sigma=0.5")}
    row = table[("lqr1d", "gaps", "iterations=30, sigma=0.3162")]
    evaluations = []
    for s in ours:
        with open_run(s.path) as run:
            evaluations.append(run.evaluation.J)
    assert int(row["seeds"]) == 2 and float(row["J_mean"]) == pytest.approx(np.mean(evaluations), rel=1e-12)
    single = table[("lqr1d", "gaps", "iterations=12, sigma=0.5")]
    assert int(single["seeds"]) == 1 and float(single["iterations_mean"]) == 12
    assert float(single["J_star_exact"]) != pytest.approx(float(row["J_star_exact"]))  # its own sigma
    md = (folder / "report.md").read_text()
    assert "| lqr1d | gaps | iterations=12, sigma=0.5 | 1 |" in md and "the same run (settings and seed) as" in md
    doc = json.loads((folder / "report.json").read_text())
    assert len(doc["runs"]) == 3 and doc["duplicates"][0]["path"].endswith(f"backup/{ours[0].path.name}")


def test_report_leaves_out_hidden_files(swept, tmp_path):
    """A sweep killed (-9) while it measured the record size leaves its probe .estimate-ENV-ALGO.mcap
    (a 2-iteration record): the report read it as a run."""
    out, specs, _ = swept
    folder = tmp_path / "r"
    (folder / ".hidden").mkdir(parents=True)
    (folder / specs[0].path.name).write_bytes(specs[0].path.read_bytes())
    probe = Config(**{**specs[0].config.to_dict(), "iterations": 2, "eval_episodes": 0, "seed": 5})
    reference(probe, folder / f".estimate-{probe.env}-{probe.algo}.mcap")
    reference(probe, folder / ".hidden" / "x.mcap")
    result = report(folder)
    assert [Path(r.path).name for r in result.runs] == [specs[0].path.name] and len(result.rows) == 1


def test_a_figure_whose_runs_are_gone_is_removed_and_nothing_else(swept, tmp_path):
    """Reporting again after an environment's records left the folder: its learning-curve and
    partition figures went on sitting beside the new ones, and a copy of figures/ (as
    docs/results takes) showed them. Files the report did not make stay."""
    out, specs, _ = swept
    folder = tmp_path / "r"
    folder.mkdir()
    for s in specs:
        (folder / s.path.name).write_bytes(s.path.read_bytes())
    first = report(folder)
    assert "figures/learning-minigolf.png" in first.figures and (folder / "figures/learning-minigolf.png").exists()
    (folder / "figures" / "mine.png").write_bytes(b"not the report's")
    for s in specs:
        if s.config.env == "minigolf":
            (folder / s.path.name).unlink()
    second = report(folder)
    names = sorted(p.name for p in (folder / "figures").iterdir())
    assert names == sorted([Path(f).name for f in second.figures] + ["mine.png"])
    assert not any("minigolf" in n for n in names)


def test_report_names_a_corrupt_record_and_goes_on(swept, tmp_path):
    out, specs, _ = swept
    folder = tmp_path / "mixed"
    folder.mkdir()
    for s in specs[:2]:
        (folder / s.path.name).write_bytes(s.path.read_bytes())
    cut = specs[4].path.read_bytes()  # a run still going (or crashed): no evaluation, no summary
    (folder / specs[4].path.name).write_bytes(cut[: len(cut) // 2])
    bad = folder / "broken.mcap"
    data = bytearray(specs[2].path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte inside a chunk
    bad.write_bytes(bytes(data))
    done = cli("report", str(folder))
    assert done.returncode == 0, done.stderr
    assert "broken.mcap" in done.stderr and "left out" in done.stderr
    md = (folder / "report.md").read_text()
    assert "Unreadable, left out" in md and "broken.mcap" in md
    assert "Incomplete run" in md and specs[4].path.name in md and "No recorded evaluation" in md


@pytest.mark.parametrize("blocked", ["figures", "report.md", "figures/final-J.png"])
def test_report_that_cannot_write_its_files_is_one_line_and_exit_2(swept, tmp_path, blocked):
    """(a file where the figures folder goes, or a folder where a file goes, was a traceback)"""
    out, specs, _ = swept
    folder = tmp_path / "r"
    folder.mkdir()
    (folder / specs[0].path.name).write_bytes(specs[0].path.read_bytes())
    if blocked == "figures":
        (folder / "figures").write_text("not a folder")
    else:
        (folder / blocked).mkdir(parents=True)
    done = cli("report", str(folder))
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith("gaps report: error: ") and blocked.split("/")[0] in done.stderr


def test_report_of_runs_without_an_evaluation(tmp_path):
    """A group whose records all lack /run/evaluation (cut short: a sweep still running) is
    reported with what it has; the final-J figure does not fail on it."""
    full = reference(Config(env="lqr1d", algo="gaps", iterations=12, eval_episodes=50), tmp_path / "full.mcap")
    folder = tmp_path / "cut"
    folder.mkdir()
    data = full.read_bytes()
    (folder / "lqr1d-gaps-seed0.mcap").write_bytes(data[: len(data) // 2])
    result = report(folder)
    assert [r.final_J for r in result.runs] == [None] and (folder / "figures" / "final-J.png").exists()
    assert "No recorded evaluation" in (folder / "report.md").read_text()


@pytest.mark.parametrize("args", [
    ["sweep", "--env", "lqr1d,nope", "--out", "D"],
    ["sweep", "--env", "lqr1d", "--seeds", "0", "--out", "D"],
    ["sweep", "--env", "lqr1d", "--workers", "0", "--out", "D"],
    ["sweep", "--env", "lqr1d", "--out", "/proc/forbidden"],
    ["sweep", "--env", "lqr1d", "--executor", "ray", "--ray-address", "127.0.0.1:9", "--out", "D"],
    # (a malformed address was refused with Python's "invalid literal for int()")
    ["sweep", "--env", "lqr1d", "--executor", "ray", "--ray-address", "nonsense", "--out", "D"],
    ["sweep", "--env", "lqr1d", "--iterations", "0", "--out", "D"],
    ["report", "EMPTY"],
    ["report", "missing-dir"],
    ["reproduce", "table1", "--envs", "lqr3d"],
    # (an empty --out, e.g. an unset shell variable, swept into the current folder)
    ["sweep", "--env", "lqr1d", "--iterations", "2", "--out", ""],
    ["reproduce", "table1", "--envs", "lqr1d", "--out", " "],
    # (argparse read --seed 5 as an abbreviation of --seeds 5: seeds 0-4 instead of seed 5)
    ["sweep", "--env", "lqr1d", "--seed", "5", "--iterations", "2", "--out", "D"],
    ["reproduce", "table1", "--envs", "lqr1d", "--seed", "5", "--out", "D"],
])
def test_bad_input_is_one_line_and_exit_2(args, tmp_path):
    (tmp_path / "EMPTY").mkdir()
    done = cli(*args, cwd=tmp_path)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr, done.stderr
    assert "invalid literal" not in done.stderr, done.stderr
    assert not (tmp_path / "D" / "sweep.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) in (["EMPTY"], ["D", "EMPTY"])  # nothing else written


@pytest.mark.parametrize("content", ['{"earlier_command_lines": "x"}', '{"runs": 5}', '{"runs": [{"name": []}]}',
                                     '[1]', "not json"])
def test_a_damaged_sweep_json_is_started_afresh(content, tmp_path):
    """(valid JSON of other types than sweep.json's was a TypeError traceback)"""
    (tmp_path / "sweep.json").write_text(content)
    sweep_file = sweep_module.SweepFile(tmp_path, ["gaps", "sweep"], "local", 1, NO_RERUN)
    (spec,) = plan(["lqr1d"], ["gaps"], [0], {"iterations": 2}, tmp_path)
    sweep_file.write([sweep_module.RunStatus(spec)])
    doc = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["name"] for r in doc["runs"]] == [spec.name] and doc["command_line"] == "gaps sweep"


def test_a_sweep_json_that_cannot_be_written_is_refused_before_any_run(tmp_path):
    """(a folder named sweep.json was a traceback after the runs had been planned, and left a
    .sweep-*.json behind)"""
    (tmp_path / "sweep.json").mkdir()
    (spec,) = plan(["lqr1d"], ["gaps"], [0], {"iterations": 2}, tmp_path)
    with pytest.raises(SweepError, match="cannot write .*sweep.json"):
        sweep([spec], tmp_path, workers=1, options=NO_RERUN, quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.json"]


def test_ctrl_c_stops_the_sweep_cleanly_and_running_it_again_finishes(tmp_path):
    out = tmp_path / "int"
    args = ["sweep", "--env", "lqr1d", "--algo", "gaps", "--seeds", "3", "--out", str(out), "--workers", "2",
            "--iterations", "2000", "--no-rerun", "--eval-episodes", "200"]
    proc = subprocess.Popen([sys.executable, "-m", "replay.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(out.glob("*.mcap")):
        time.sleep(0.05)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    doc = json.loads((out / "sweep.json").read_text())
    statuses = sorted(r["status"] for r in doc["runs"])
    assert "interrupted" in statuses and "running" not in statuses, statuses
    for r in doc["runs"]:
        if r["status"] == "interrupted":
            with open_run(r["path"]) as run:
                assert run.complete and run.finished.reason == "interrupted"
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    for spec in plan(["lqr1d"], ["gaps"], [0, 1, 2], {"iterations": 2000, "eval_episodes": 200}, out):
        assert_identical(spec.path, reference(spec.config, tmp_path / f"ref-{spec.name}.mcap"))


def _start_sweep(out: Path, seeds: int = 2) -> tuple[list[str], subprocess.Popen]:
    """A sweep in its own process group, returned once its runs are training."""
    args = ["sweep", "--env", "lqr1d", "--algo", "gaps", "--seeds", str(seeds), "--out", str(out), "--workers", "2",
            "--iterations", "2000", "--no-rerun", "--eval-episodes", "200"]
    proc = subprocess.Popen([sys.executable, "-m", "replay.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("*.mcap"))) < 2:
        time.sleep(0.05)
    time.sleep(1.0)
    return args, proc


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and "spawn_main" in (stat.parent / "cmdline").read_text():
            kids.append(int(stat.parent.name))
    return kids


def _assert_consistent(out: Path) -> dict:
    """sweep.json says what is on disk: nothing 'running', no run marker left."""
    doc = json.loads((out / "sweep.json").read_text())
    assert all(r["status"] != "running" for r in doc["runs"]), [r["status"] for r in doc["runs"]]
    assert not list(out.glob("*.running"))
    return doc


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_to_the_process_group_stops_the_sweep_cleanly(sig, tmp_path):
    """kill -TERM -PGID (a batch scheduler, a container stop) or a closed terminal (SIGHUP) reach
    every worker too: the runs end as interrupted records, as with Ctrl-C."""
    out = tmp_path / "group"
    _, proc = _start_sweep(out)
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    doc = _assert_consistent(out)
    interrupted = [r for r in doc["runs"] if r["status"] == "interrupted"]
    assert interrupted, doc["runs"]
    for r in interrupted:
        with open_run(r["path"]) as run:
            assert run.complete and run.finished.reason == "interrupted"
            assert r["iterations"] == run.n_iterations > 0  # what the record holds
    assert "stopped after" in err


def test_a_killed_worker_fails_its_run_and_the_sweep_goes_on(tmp_path):
    out = tmp_path / "killed"
    args, proc = _start_sweep(out, seeds=3)
    workers = _children(proc.pid)
    assert len(workers) == 2, workers
    os.kill(workers[0], signal.SIGKILL)  # e.g. the out-of-memory killer
    _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 1 and "Traceback" not in err, err
    assert "worker process died" in err
    doc = _assert_consistent(out)
    assert [r["status"] for r in doc["runs"]].count("done") >= 1, doc["runs"]
    again = cli(*args)  # continues what the dead worker left, exactly
    assert again.returncode == 0, again.stderr
    for spec in plan(["lqr1d"], ["gaps"], [0, 1, 2], {"iterations": 2000, "eval_episodes": 200}, out):
        assert_identical(spec.path, reference(spec.config, tmp_path / f"ref-{spec.name}.mcap"))


@pytest.mark.parametrize("algo,mode,low", [("gaps", "all", 0.75), ("gaps", "searches", 0.75), ("gaps", "none", 0.4),
                                           ("gpomdp", "searches", 0.75), ("gpomdp", "none", 0.75)])
def test_projected_size_is_near_the_real_record(algo, mode, low, tmp_path):
    """The disk check before a sweep: the projection from a short probe is near the record the run
    then writes (it was 3-37 times too large: the file's fixed part counted once per iteration).
    Without batches, GAPS's gradients (N x d per iteration) grow with its regions, which the
    probe's first iterations do not show: there the projection is low."""
    (spec,) = plan(["lqr1d"], [algo], [0], {"iterations": 300, "eval_episodes": 0}, tmp_path)
    options = RecordOptions(record_batches=mode, rerun=False)
    projected = projected_bytes([spec], {spec.name: 300}, options, tmp_path)[spec.name]
    rec = McapRecorder(spec.path, command_line=["test"], record_batches=mode)
    try:
        train(spec.config, rec)
    finally:
        rec.close()
    assert low <= projected / spec.path.stat().st_size <= 1.25
    assert not list(tmp_path.glob(".estimate-*"))


def test_an_interrupted_size_probe_leaves_no_file(tmp_path, monkeypatch):
    """Ctrl-C while the sweep records its size probe: no .estimate-*.mcap is left (a report
    would read it as a run)."""
    real = sweep_module.train

    def interrupted_after_recording(config, recorder):
        real(config, recorder)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_module, "train", interrupted_after_recording)
    (spec,) = plan(["lqr1d"], ["gaps"], [0], {"iterations": 50}, tmp_path)
    with pytest.raises(KeyboardInterrupt):
        projected_bytes([spec], {spec.name: 50}, NO_RERUN, tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("env,algo", [("lqr2d", "gaps"), ("minigolf", "gpomdp")])
def test_a_fresh_runs_summary_is_what_its_record_says(env, algo, tmp_path):
    """The worker's status line of a fresh run comes from the training result, not from reading
    the record back: both must agree (wall time aside, measured by each its own way)."""
    (spec,) = plan([env], [algo], [3], {"iterations": 40, "eval_episodes": 200, "batch": 30}, tmp_path)
    outcome = sweep_module.run_one(spec.as_dict(), sweep_module.asdict(NO_RERUN), ["test"])
    with open_run(spec.path) as run:
        recorded = sweep_module.run_summary(run)
    assert outcome["status"] == "done"
    assert {k: outcome[k] for k in recorded if k != "wall_time_s"} == {k: v for k, v in recorded.items() if k != "wall_time_s"}
    assert recorded["splits"] > 0 or algo == "gpomdp"
    assert abs(outcome["wall_time_s"] - recorded["wall_time_s"]) < 0.5


@pytest.mark.parametrize("how", ["diverged", "interrupted"])
def test_a_run_that_ended_early_says_what_its_record_holds(how, tmp_path):
    """(a diverged run's status line had no iterations, parameters or splits: its record has them)"""
    settings = {"iterations": 50, "eval_episodes": 30, "batch": 20}
    if how == "diverged":
        settings.update(step_size=1e6, optimizer="constant", batch=100)
    (spec,) = plan(["lqr1d"], ["gpomdp"], [0], settings, tmp_path)
    stop = None
    if how == "interrupted":
        import threading  # noqa: PLC0415

        stop = threading.Event()
        stop.set()  # the run stops after its first iteration
    with np.errstate(all="ignore"):
        outcome = sweep_module.run_one(spec.as_dict(), sweep_module.asdict(NO_RERUN), ["test"], stop=stop)
    with open_run(spec.path) as run:
        recorded = sweep_module.run_summary(run)
        assert run.finished.reason == how and run.n_iterations >= 1
    assert outcome["status"] == ("failed" if how == "diverged" else "interrupted")
    assert {k: outcome.get(k) for k in recorded if k != "wall_time_s"} == \
        {k: v for k, v in recorded.items() if k != "wall_time_s"}
