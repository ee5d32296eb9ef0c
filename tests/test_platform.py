"""The same record on any x86-64 CPU: pinned CPU paths in every process, the platform in every
record, and re-checks that tell rounding from a changed decision (issue 18, docs/reproducibility.md).

The records in tests/data/xmachine/ were made on an AMD EPYC without AVX-512 before the pin
existed (its numpy dispatched to AVX2, its OpenBLAS ran Zen kernels). The pinned paths compute
the same bits as that machine did for these commands, on this machine whatever its CPU: the
tests re-check each record bit for bit and re-make it.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import dataclasses

import numpy as np
import pytest
from conftest import cli_in_process, record_run, write_events

from gaps import Config, cpu_dispatch
from gaps.events import SplitSearched
from recorders.platform_info import compare, describe
from replay import diff, open_run, recheck
from replay.rounding import ULP_BOUND, Discrepancy, RoundingSummary, compare_values, ulps

REPO = Path(__file__).resolve().parent.parent
XMACHINE = REPO / "tests" / "data" / "xmachine"
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
# file -> the `gaps train` flags it was made with (tests/data/xmachine/README.md)
XMACHINE_RECORDS = {
    "lqr1d-gaps-seed0-30.mcap": "--env lqr1d --algo gaps --iterations 30 --seed 0",
    "lqr1d-gaps-ip-seed0-30.mcap": "--env lqr1d --algo gaps --iterations 30 --seed 0 --split-test inner-product",
    "lqr2d-gaps-seed1-40.mcap": "--env lqr2d --algo gaps --iterations 40 --seed 1",
    "swimmer-gaps-seed0-2.mcap": "--env swimmer --algo gaps --iterations 2 --batch 10 --seed 0 --threads 1",
}
@pytest.fixture(scope="module")
def sample_events(tmp_path_factory):
    """The events of the sample's run (lqr1d, 30 iterations, seed 0: two splits)."""
    return record_run(Config(env="lqr1d", algo="gaps", iterations=30, seed=0),
                      tmp_path_factory.mktemp("platform") / "sample.mcap").events


x86_only = pytest.mark.skipif(platform.machine() not in cpu_dispatch.X86_64, reason="the pin is for x86-64 only")


def gaps(*args: str, env: dict | None = None, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})}, timeout=300)


def unpinned_environment() -> dict:
    """This process's environment without the pin's variables (as a shell would start a child)."""
    return {k: v for k, v in os.environ.items() if k not in cpu_dispatch.PINNED_ENVIRONMENT}


# -- every record of the other machine re-checks, and is re-made identically here ---------------------

@pytest.mark.parametrize("name", sorted(XMACHINE_RECORDS))
def test_every_record_of_the_other_machine_rechecks_bit_for_bit(name):
    report = recheck(open_run(XMACHINE / name))
    assert report.exact, report.rounding.sentence()
    assert report.same_numerics is None and "names no platform" in report.platform  # made before records named it


@x86_only
@pytest.mark.parametrize("name", sorted(XMACHINE_RECORDS))
def test_the_other_machines_commands_remade_here_give_identical_records(tmp_path, name):
    out = tmp_path / name
    made = gaps("train", *XMACHINE_RECORDS[name].split(), "--quiet", "--no-rerun", "--out", str(out))
    assert made.returncode == 0, made.stderr
    result = diff(out, XMACHINE / name)
    assert result.identical, (result.detail, result.rounding.sentence())


def test_the_committed_sample_is_the_other_machines_record_and_rechecks_exactly():
    assert diff(SAMPLE, XMACHINE / "lqr1d-gaps-seed0-30.mcap").identical
    run = open_run(SAMPLE)
    report = recheck(run)
    assert report.exact and report.ok
    assert run.platform["pin.applied"] == "yes" and run.platform["blas.numpy.core"] == cpu_dispatch.BLAS_CORE
    cli = gaps("replay", "recheck", str(SAMPLE), "--exact")
    assert cli.returncode == 0 and "decisions: identical; values: identical" in cli.stdout, cli.stdout


# -- the pin reaches every process that computes ------------------------------------------------------

@x86_only
def test_this_process_runs_the_pinned_paths():
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    assert cpu_dispatch.outcome()["applied"] == "yes"
    assert [t for t in __cpu_dispatch__ if __cpu_features__.get(t)] == []  # numpy on its baseline
    here = describe()
    assert here["blas.numpy.core"] == cpu_dispatch.BLAS_CORE and here["blas.numpy.threads"] == "1"


@x86_only
def test_the_gaps_command_pins_before_numpy_loads_and_the_record_says_so(tmp_path):
    """Started without the variables (as from a shell): the command sets them itself."""
    out = tmp_path / "run.mcap"
    clean = subprocess.run([sys.executable, "-m", "replay.cli", "train", "--env", "lqr1d", "--iterations", "3",
                            "--quiet", "--no-rerun", "--out", str(out)], capture_output=True, text=True,
                           env={**unpinned_environment(), "PYTHONPATH": str(REPO)}, cwd=tmp_path, timeout=300)
    assert clean.returncode == 0, clean.stderr
    p = open_run(out).platform
    assert p["pin.applied"] == "yes" and p["pin.reason"] == "set before numpy was imported"
    assert p["numpy.simd_in_use"] == "" and p["blas.numpy.core"] == cpu_dispatch.BLAS_CORE
    assert p["blas.numpy.threads"] == "1" and p["numerics"] == describe()["numerics"]
    info = json.loads(gaps("replay", "info", "--json", str(out)).stdout)["platform"]
    assert info["numpy"]["simd_in_use"] == "" and info["blas"]["numpy"]["core"] == cpu_dispatch.BLAS_CORE
    assert info["cpu"]["model"] == describe()["cpu.model"] and "numerics" in info and "python" in info


@x86_only
def test_a_child_that_imports_numpy_first_inherits_the_pin():
    """The Rerun writer, a spawned sweep worker, a Ray worker on this machine: children get the
    variables from this process's environment, whatever they import first."""
    child = subprocess.run([sys.executable, "-c", "import numpy; from numpy._core._multiarray_umath import "
                            "__cpu_dispatch__ as d, __cpu_features__ as f; print([t for t in d if f.get(t)])"],
                           capture_output=True, text=True, timeout=60)
    assert child.stdout.strip() == "[]"


@x86_only
def test_a_sweep_worker_computes_with_the_pinned_paths(tmp_path):
    out = tmp_path / "sweep"
    swept = subprocess.run([sys.executable, "-m", "replay.cli", "sweep", "--env", "lqr1d", "--algo", "gaps",
                            "--seeds", "1", "--iterations", "3", "--eval-episodes", "10", "--no-rerun", "--quiet",
                            "--workers", "1", "--out", str(out)], capture_output=True, text=True, timeout=300,
                           env={**unpinned_environment(), "PYTHONPATH": str(REPO)})
    assert swept.returncode == 0, swept.stderr
    (record,) = out.glob("*.mcap")
    p = open_run(record).platform
    assert p["numpy.simd_in_use"] == "" and p["blas.numpy.core"] == cpu_dispatch.BLAS_CORE


@x86_only
def test_native_dispatch_on_request_and_the_record_says_not_pinned(tmp_path):
    out = tmp_path / "native.mcap"
    made = subprocess.run([sys.executable, "-m", "replay.cli", "train", "--env", "lqr1d", "--iterations", "3",
                           "--quiet", "--no-rerun", "--out", str(out)], capture_output=True, text=True, timeout=300,
                          env={**unpinned_environment(), "PYTHONPATH": str(REPO), cpu_dispatch.OPT_OUT: "native"})
    assert made.returncode == 0, made.stderr
    p = open_run(out).platform
    assert p["pin.applied"] == "no" and p["pin.reason"] == f"{cpu_dispatch.OPT_OUT}=native"
    if "avx" in p["cpu.flags"].split():
        assert p["blas.numpy.core"] != cpu_dispatch.BLAS_CORE  # OpenBLAS's own choice for this CPU
    info = gaps("replay", "info", str(out)).stdout
    assert "not pinned (GAPS_CPU_DISPATCH=native)" in info


@x86_only
def test_a_variable_the_user_set_is_kept_and_named(tmp_path):
    out = tmp_path / "threads.mcap"
    made = subprocess.run([sys.executable, "-m", "replay.cli", "train", "--env", "lqr1d", "--iterations", "3",
                           "--quiet", "--no-rerun", "--out", str(out)], capture_output=True, text=True, timeout=300,
                          env={**unpinned_environment(), "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "2"})
    assert made.returncode == 0, made.stderr
    p = open_run(out).platform
    assert p["pin.applied"] == "partly" and "OPENBLAS_NUM_THREADS" in p["pin.reason"]
    assert p["blas.numpy.threads"] == "2" and p["numerics"] != describe()["numerics"]


def test_pin_does_nothing_once_numpy_is_loaded():
    """In this process numpy is loaded: pin() reports what happened when gaps was first imported
    and never changes the environment afterwards."""
    before = dict(os.environ)
    assert cpu_dispatch.pin() == cpu_dispatch.outcome()
    assert dict(os.environ) == before


# -- platform comparisons -------------------------------------------------------------------------------

def test_platform_comparison_sentences():
    here = describe()
    assert compare(here, here).same_numerics and compare(here, here).same_cpu
    other_cpu = {**here, "cpu.model": "AMD EPYC", "cpu.vendor": "AuthenticAMD"}
    c = compare(other_cpu, here)
    assert c.same_numerics and c.same_cpu is False and "same bits are expected" in c.sentence
    other_paths = {**here, "numerics": here["numerics"].replace("baseline X86_V2", "X86_V3 X86_V4")}
    c = compare(other_paths, here)
    assert c.same_numerics is False and "may differ in the last bits" in c.sentence
    assert compare(None, here).same_numerics is None


def test_resume_of_a_record_with_other_paths_says_what_it_means(tmp_path):
    source = tmp_path / "x.mcap"
    source.write_bytes((XMACHINE / "lqr1d-gaps-seed0-30.mcap").read_bytes())
    out = tmp_path / "more.mcap"
    resumed = gaps("resume", str(source), "--iterations", "32", "--out", str(out), "--no-rerun", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    assert "names no platform" in resumed.stderr and "continued iterations are computed with this machine's" in resumed.stderr
    run = open_run(out)
    assert run.n_iterations == 32 and [start for start, _ in run.platforms] == [0, 30]
    assert run.platforms[0][1] == {} and run.platforms[1][1]["numerics"] == describe()["numerics"]


# -- rounding: decisions exactly, values in ulps ----------------------------------------------------

def test_ulps_are_counted_on_the_fields_scale():
    one = np.float64(1.0)
    assert ulps(one, np.nextafter(one, 2.0)) == 1.0
    assert ulps(one, one) == 0.0 and ulps(np.nan, np.nan) == 0.0 and np.isinf(ulps(np.nan, 1.0))
    field = np.array([1.0, 1e-12])  # a small entry moves on the scale of the field's largest one
    moved = field.copy()
    moved[1] = 1e-12 + np.spacing(1.0)
    assert ulps(field, moved).max() == pytest.approx(1.0)
    assert ulps(np.float64(1e-300), np.float64(2e-300)) > 1e10  # a scalar on its own scale


def test_discrepancies_are_told_apart():
    out: list[Discrepancy] = []
    compare_values({"rayleigh_p": np.array([0.5, 0.25]), "valid": np.array([True, False]), "threshold": 0.3,
                    "chosen": 1},
                   {"rayleigh_p": np.array([np.nextafter(0.5, 1.0), 0.25]), "valid": np.array([True, True]),
                    "threshold": np.nextafter(0.3, 1.0), "chosen": 1}, "search 0", 7, "split search", out)
    by_field = {d.path.split("[")[0]: d for d in out}
    assert by_field["search 0.rayleigh_p"].kind == "value" and by_field["search 0.rayleigh_p"].ulps == pytest.approx(1)
    assert by_field["search 0.valid"].kind == "decision" and by_field["search 0.threshold"].kind == "decision"
    assert "search 0.chosen" not in by_field
    summary = RoundingSummary.of(out)
    assert not summary.within() and len(summary.decisions) == 2
    assert "values: within 1 ulp (max at iteration 7, search 0.rayleigh_p[0]" in summary.sentence()


def test_recheck_tells_rounding_from_a_changed_decision(tmp_path, sample_events):
    """A recorded statistic one ulp off: decisions identical, values within the bound (exit 0,
    --exact exit 1); a flipped valid flag: a decision differs (exit 1)."""
    events = list(sample_events)
    i, s = next((i, e) for i, e in enumerate(events) if isinstance(e, SplitSearched) and e.result.found)

    def with_test(**changes):
        e = list(events)
        e[i] = dataclasses.replace(s, result=dataclasses.replace(s.result, test=dataclasses.replace(s.result.test, **changes)))
        return e

    p = s.result.test.rayleigh_p.copy()
    p[0] = np.nextafter(p[0], 1.0)
    write_events(tmp_path / "ulp.mcap", with_test(rayleigh_p=p))
    report = recheck(open_run(tmp_path / "ulp.mcap"))
    assert report.ok and not report.exact and not report.rounding.decisions
    assert 0 < report.rounding.max_ulps <= 1
    cli = gaps("replay", "recheck", str(tmp_path / "ulp.mcap"))
    assert cli.returncode == 0 and "values equal up to rounding" in cli.stdout and "rayleigh_p" in cli.stdout
    assert gaps("replay", "recheck", str(tmp_path / "ulp.mcap"), "--exact").returncode == 1
    # the same record against the untouched one: equal up to rounding, not identical
    write_events(tmp_path / "orig.mcap", events)
    d = diff(tmp_path / "orig.mcap", tmp_path / "ulp.mcap")
    assert not d.identical and d.equal_up_to_rounding and "rayleigh_p[0]" in d.detail
    text = gaps("replay", "diff", str(tmp_path / "orig.mcap"), str(tmp_path / "ulp.mcap"))
    assert text.returncode == 1 and text.stdout.startswith("equal up to rounding: decisions: identical")
    assert gaps("replay", "diff", str(tmp_path / "orig.mcap"), str(tmp_path / "ulp.mcap"),
                "--tolerance", str(ULP_BOUND)).returncode == 0
    js = json.loads(gaps("replay", "diff", "--json", str(tmp_path / "orig.mcap"), str(tmp_path / "ulp.mcap")).stdout)
    assert js["equal_up_to_rounding"] and js["first"]["field"].startswith("search 0.rayleigh_p") and js["max_ulps"] <= 1
    # a flipped decision
    valid = s.result.test.valid.copy()
    valid[int(np.argmin(valid))] = True
    write_events(tmp_path / "flip.mcap", with_test(valid=valid))
    flipped = recheck(open_run(tmp_path / "flip.mcap"))
    assert not flipped.ok and any(d.kind == "decision" and d.path.endswith("test.valid") for d in flipped.differences)
    d = diff(tmp_path / "orig.mcap", tmp_path / "flip.mcap")
    assert not d.equal_up_to_rounding and d.rounding.decisions and "valid" in d.detail
    assert gaps("replay", "diff", str(tmp_path / "orig.mcap"), str(tmp_path / "flip.mcap"),
                "--tolerance", "1e9").returncode == 1


def test_records_made_before_the_pin_recheck_within_the_bound():
    """tests/data/legacy-* were made on an AVX-512 machine with its own dispatch: every decision
    reproduces, values within the bound, not bit for bit."""
    for name in ("legacy-lqr1d-gaps.mcap", "legacy-minigolf-gaps.mcap"):
        report = recheck(open_run(REPO / "tests" / "data" / name))
        assert report.ok and not report.rounding.decisions, (name, report.rounding.sentence())


# -- hostile input: damaged platform metadata, odd flags, other float types (review of issue 18) ---------

cli = cli_in_process


def with_metadata(source: Path, dest: Path, **changes) -> Path:
    """A copy of the record `source` whose metadata record NAME (dots as "__": gaps__platform) is
    changes[NAME](its string map), as a hand-edited record would be: messages copied as they are."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    edits = {name.replace("__", "."): edit for name, edit in changes.items()}
    with open(source, "rb") as f, open(dest, "wb") as g:
        reader, writer = make_reader(f), Writer(g)
        writer.start(profile="gaps", library="test")
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for m in reader.iter_metadata():
            edit = edits.get(m.name, lambda meta: meta)
            writer.add_metadata(m.name, edit(dict(m.metadata)))
        writer.finish()
    return dest


DAMAGED = {  # what a hand-edited or corrupted record may hold where gaps.platform / resumed_from belong
    "colliding keys": {"gaps__platform": lambda m: {**m, "cpu.model.extra": "x", "numpy": "flat"}},
    "no numerics line": {"gaps__platform": lambda m: {k: v for k, v in m.items() if k != "numerics"}},
    "huge values": {"gaps__platform": lambda m: {**m, "cpu.model": "x" * 200_000, "numerics": "y" * 200_000}},
    "resumed at a non-ASCII digit": {"gaps__run": lambda m: {**m, "resumed_from": '[{"resumed_at_iteration": "\u00b2"}]'}},
    "resumed at 5000 digits": {"gaps__run": lambda m: {**m, "resumed_from": json.dumps([{"resumed_at_iteration": "9" * 5000}])}},
    "resumed_from a dict": {"gaps__run": lambda m: {**m, "resumed_from": '{"resumed_at_iteration": 3}'}},
    "resumed_from not JSON": {"gaps__run": lambda m: {**m, "resumed_from": "[{"}},
    "source platform junk": {"gaps__run": lambda m: {**m, "resumed_from": json.dumps(
        [{"resumed_at_iteration": 5, "source_platform": {"numerics": [1], "a.b": 1, "a.b.c": {"d": 2}}}])}},
}


@pytest.mark.parametrize("damage", sorted(DAMAGED))
def test_a_damaged_platform_record_is_read_and_shown_never_a_traceback(tmp_path, capsys, damage):
    damaged = with_metadata(SAMPLE, tmp_path / "damaged.mcap", **DAMAGED[damage])
    code, text, err = cli(capsys, "replay", "info", str(damaged))
    assert code == 0 and not err and "platform:" in text
    assert max(len(line) for line in text.splitlines()) < 2000  # a recorded value is shown cut, not whole
    code, text, _ = cli(capsys, "replay", "info", "--json", str(damaged))
    assert code == 0 and isinstance(json.loads(text)["platform"], dict)
    for a, b in ((SAMPLE, damaged), (damaged, SAMPLE)):  # the damaged side as A and as B
        code, text, err = cli(capsys, "replay", "diff", str(a), str(b))
        assert code == 0 and text.startswith("identical") and not err
    assert all(isinstance(start, int) and start >= 0 for start, _ in open_run(damaged).platforms)


def test_platform_json_keeps_every_key_of_a_colliding_map():
    from recorders.platform_info import as_json

    nested = as_json({"cpu": "flat", "cpu.model": "M", "a.b": "1", "a.b.c": "2", "x.y": "3"})
    assert nested == {"cpu": "flat", "cpu.model": "M", "a": {"b": "1"}, "a.b.c": "2", "x": {"y": "3"}}
    assert as_json("not a map") is None


@pytest.mark.parametrize("resumed_from", ['{"a": 1}', "[{", "7"])
def test_resume_of_a_record_with_a_damaged_resumed_from_keeps_it(tmp_path, capsys, resumed_from):
    damaged = with_metadata(SAMPLE, tmp_path / "damaged.mcap", gaps__run=lambda m: {**m, "resumed_from": resumed_from})
    out = tmp_path / "more.mcap"
    code, _, err = cli(capsys, "resume", str(damaged), "--iterations", "31", "--out", str(out), "--no-rerun", "--quiet")
    assert code == 0, err
    history = json.loads(open_run(out).metadata["gaps.run"]["resumed_from"])
    assert history[0] == {"unreadable_resumed_from": resumed_from} and history[1]["resumed_at_iteration"] == 30


@pytest.mark.parametrize("tolerance", ["-1", "nan", "inf", "-inf"])
def test_diff_refuses_a_tolerance_that_is_not_a_finite_count_of_ulps(capsys, tolerance):
    code, text, err = cli(capsys, "replay", "diff", str(SAMPLE), str(SAMPLE), f"--tolerance={tolerance}")
    assert code == 2 and not text and len(err.strip().splitlines()) == 1 and "--tolerance" in err


def test_diff_counts_every_difference_not_only_the_listed_ones(tmp_path, capsys, sample_events, monkeypatch):
    """diff lists a bounded number of differences per kind (MAX_LISTED; here 5, to keep the record
    small): the counts in the sentence and the JSON are of all of them."""
    import sys

    from gaps.events import IterationDone

    diff_module = sys.modules["replay.diff"]  # (`replay.diff` is also the function)

    monkeypatch.setattr(diff_module, "MAX_LISTED", 5)
    nudged = [dataclasses.replace(e, grad_norm=float(np.nextafter(e.grad_norm, np.inf)))
              if isinstance(e, IterationDone) else e for e in sample_events]
    write_events(tmp_path / "a.mcap", sample_events)
    write_events(tmp_path / "b.mcap", nudged)
    result = diff(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert result.equal_up_to_rounding and len(result.rounding.values) == 5
    assert result.rounding.n_values == 30 and "30 fields differ" in result.rounding.sentence()
    code, text, _ = cli(capsys, "replay", "diff", "--json", str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap"))
    js = json.loads(text)
    assert code == 1 and js["values_differing"] == 30 and js["differences_listed"] == 5


def test_float32_fields_are_counted_in_float32_ulps():
    one = np.float32(1.0)
    assert ulps(np.array([one]), np.array([np.nextafter(one, np.float32(2))]))[0] == 1.0
    # a float32 record's states against a float64 record's: counted in the coarser type's ulps
    assert ulps(np.array([one]), np.array([1.0 + 2 ** -24]))[0] == 0.5
    assert ulps(np.float64(1.0), np.nextafter(1.0, 2.0)) == 1.0  # float64 unchanged


def test_a_float32_record_one_float32_ulp_off_is_equal_up_to_rounding(tmp_path, sample_events):
    from recorders.mcap_recorder import McapRecorder
    from gaps.events import IterationDone

    def write(path, events):
        rec = McapRecorder(path, command_line=["test"], record_dtype="float32")
        for e in events:
            rec.record(e)
        rec.close()

    i, it = next((i, e) for i, e in enumerate(sample_events) if isinstance(e, IterationDone) and e.iteration == 3)
    states = it.batch.states.astype(np.float32)
    states[0, 1, 0] = np.nextafter(states[0, 1, 0], np.float32(np.inf))
    moved = list(sample_events)
    moved[i] = dataclasses.replace(it, batch=dataclasses.replace(it.batch, states=states.astype(np.float64)))
    write(tmp_path / "a.mcap", sample_events)
    write(tmp_path / "b.mcap", moved)
    result = diff(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert result.equal_up_to_rounding and "states" in result.first.path, result.detail
    assert result.rounding.max_ulps <= 1.0


def test_the_sign_of_a_zero_is_a_value_of_zero_ulps_or_a_changed_decision():
    out: list[Discrepancy] = []
    compare_values(np.array([0.0, 1.0]), np.array([-0.0, 1.0]), "search 0.ci_low", 4, "split search", out)
    (d,) = out
    assert d.kind == "value" and d.ulps == 0 and d.path.endswith("ci_low[0]") and "-0.0" in d.detail
    assert RoundingSummary.of(out).within() and d.entries == 1
    out = []
    compare_values(np.array([0.0]), np.array([-0.0]), "update.params_after", 4, "iteration", out)
    assert [d.kind for d in out] == ["decision"]  # a parameter's sign decides arctan2 & co
    out = []
    compare_values(0.0, -0.0, "scalars.J", 4, "iteration", out)
    assert [(d.kind, d.ulps) for d in out] == [("value", 0.0)]


def test_diff_of_a_record_with_a_zero_of_the_other_sign_names_the_field(tmp_path, sample_events):
    i, s = next((i, e) for i, e in enumerate(sample_events) if isinstance(e, SplitSearched)
                and (e.result.test.ci_low == 0).any())
    ci_low = s.result.test.ci_low.copy()
    ci_low[np.argmax(ci_low == 0)] = -0.0
    events = list(sample_events)
    events[i] = dataclasses.replace(s, result=dataclasses.replace(s.result, test=dataclasses.replace(s.result.test,
                                                                                                      ci_low=ci_low)))
    write_events(tmp_path / "a.mcap", sample_events)
    write_events(tmp_path / "b.mcap", events)
    result = diff(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert result.equal_up_to_rounding and "ci_low" in result.detail and "encoding" not in result.detail


def test_empty_pin_variables_count_as_unset_and_an_unknown_opt_out_is_named(tmp_path):
    probe = ("import json, os, gaps; from gaps import cpu_dispatch as c; "
             "print(json.dumps([c.outcome(), os.environ['OPENBLAS_CORETYPE']]))")
    env = {**unpinned_environment(), "PYTHONPATH": str(REPO), "OPENBLAS_CORETYPE": "", cpu_dispatch.OPT_OUT: "off"}
    child = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, env=env)
    outcome, core = json.loads(child.stdout)
    if platform.machine() in cpu_dispatch.X86_64:
        assert outcome["applied"] == "yes" and core == cpu_dispatch.BLAS_CORE
    assert "GAPS_CPU_DISPATCH='off'" in outcome["ignored"]
    warned = gaps("replay", "info", str(SAMPLE), env={cpu_dispatch.OPT_OUT: "off"})
    assert warned.returncode == 0 and "warning: ignored GAPS_CPU_DISPATCH='off'" in warned.stderr


def test_describe_looks_package_versions_up_once_per_process(monkeypatch):
    """describe() runs at every run's start; importlib.metadata scans sys.path at each look-up."""
    from recorders import platform_info

    calls = []
    real = platform_info.importlib_metadata.version
    monkeypatch.setattr(platform_info.importlib_metadata, "version", lambda name: calls.append(name) or real(name))
    if hasattr(platform_info._version, "cache_clear"):
        platform_info._version.cache_clear()
    for _ in range(3):
        platform_info.describe()
    assert sorted(calls) == sorted(set(platform_info.NUMERIC_VERSIONS) - {"numpy"})


@x86_only
def test_a_child_that_imports_numpy_first_reports_the_users_variable_as_partly_pinned():
    """A Ray worker of a run whose user kept OPENBLAS_NUM_THREADS=2: numpy loads first, with the
    inherited pin but for that variable -- partly pinned, not 'not pinned'."""
    env = {**unpinned_environment(), **cpu_dispatch.PINNED_ENVIRONMENT, "OPENBLAS_NUM_THREADS": "2",
           "PYTHONPATH": str(REPO)}
    child = subprocess.run([sys.executable, "-c", "import json, numpy, gaps; print(json.dumps(gaps.cpu_dispatch.outcome()))"],
                           capture_output=True, text=True, timeout=120, env=env)
    outcome = json.loads(child.stdout)
    assert outcome["applied"] == "partly" and "OPENBLAS_NUM_THREADS" in outcome["reason"], outcome


@x86_only
def test_the_suite_refuses_to_run_unpinned_and_says_how_to_run_it():
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "4"}
    refused = subprocess.run([sys.executable, "-m", "pytest", "tests/test_layout.py", "--collect-only", "-q",
                              "-p", "no:cacheprovider"], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert refused.returncode != 0 and "env -u OPENBLAS_NUM_THREADS make test" in refused.stdout + refused.stderr


def test_diff_compares_the_optimizer_state_as_a_decision(tmp_path):
    """docs/reproducibility.md: the optimizer state is a decision (as recheck compares it); its
    entries (update.optimizer_state.m, .v) must not be told apart as values by their own names."""
    from gaps.events import IterationDone

    events = record_run(Config(env="lqr1d", algo="gaps", iterations=3, seed=0, optimizer="adam"),
                        tmp_path / "adam.mcap").events
    i, it = next((i, e) for i, e in enumerate(events) if isinstance(e, IterationDone))
    moved = list(events)
    moved[i] = dataclasses.replace(it, optimizer_state={**it.optimizer_state,
                                                        "m": np.nextafter(it.optimizer_state["m"], np.inf)})
    write_events(tmp_path / "a.mcap", events)
    write_events(tmp_path / "b.mcap", moved)
    result = diff(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert not result.equal_up_to_rounding and result.rounding.decisions
    assert result.rounding.decisions[0].path == "update.optimizer_state.m"
