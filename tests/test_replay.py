"""Replay: rebuild policies, re-check decisions, what-if, evaluate, diff, robust reading, CLI."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import record_run, write_events
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from gaps import Config, train
import replay
from gaps.envs import make_env
from gaps.events import IterationDone, RunEvaluated, RunStarted, SplitApplied, SplitSearched
from gaps.rollout import rollout
from gaps.policies import GaussianMean, PiecewisePolicy
from recorders.mcap_reader import RecordingError
from recorders.mcap_recorder import McapRecorder
from recorders.schema import CLASSES, encode_array
from replay.commands import info_dict
from replay.diff import diff
from replay.recheck import recheck
from replay.run import open_run
from replay.whatif import plot_whatif, whatif

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "recordings" / "sample-lqr1d-gaps.mcap"
# Several expansions and some failed attempts (retries), so recheck covers both outcomes.
MANY_SPLITS = Config(env="lqr1d", algo="gaps", iterations=400, optimizer="adam", step_size=0.01,
                     expansion_retries=50, max_splits=8, seed=2)


write = write_events  # (the name these tests were written with)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "many.mcap"
    return path, record_run(MANY_SPLITS, path)


def test_recheck_reproduces_every_decision_exactly(recorded):
    path, live = recorded
    run = open_run(path)
    report = recheck(run)
    assert report.exact, report.differences[:5]  # made here: every number bit for bit, not only within ulps
    assert report.expansions == len(live.of(SplitApplied)) >= 4
    attempts = {e.iteration for e in live.of(SplitSearched)}
    assert report.attempts == len(attempts) > report.expansions  # failed attempts were re-checked too
    assert report.searches == len(live.of(SplitSearched))
    assert 0 <= report.lemma_max_relative_error < 1e-12


def test_policy_at_epoch_equals_the_live_policy(recorded):
    path, live = recorded
    run = open_run(path)
    started = live.of(RunStarted)[0]
    splits = live.of(SplitApplied)
    by_iteration = {e.iteration: e for e in live.of(IterationDone)}
    partitions = [started.partition] + [s.partition for s in splits]
    base = GaussianMean(1, MANY_SPLITS.sigma)
    live_policies = [PiecewisePolicy(partitions[e], by_iteration[s.iteration].params_before.reshape(-1, 1), base)
                     for e, s in enumerate(splits)]
    last = by_iteration[MANY_SPLITS.iterations - 1]
    live_policies.append(PiecewisePolicy(partitions[-1], last.params_after.reshape(-1, 1), base))
    assert len(run.epochs) == len(live_policies)
    states = np.linspace(-6, 6, 501)[:, None]
    for e, expected in enumerate(live_policies):
        got = run.policy_at(epoch=e)
        assert got.partition.equals(expected.partition)
        np.testing.assert_array_equal(got.theta, expected.theta)
        a1, r1 = got.act(states, np.random.default_rng(np.random.SeedSequence(e)))
        a2, r2 = expected.act(states, np.random.default_rng(np.random.SeedSequence(e)))
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(r1, r2)


def test_recorded_evaluation_is_reproduced_from_the_record(recorded):
    path, live = recorded
    (ev,) = live.of(RunEvaluated)
    with open_run(path) as run:
        assert run.evaluation == ev and ev.iterations == run.n_iterations
        again = replay.evaluate(run)  # defaults: the recorded episodes, the run's seed and stream
        assert again.matches_record and (again.J, again.J_stderr, again.episodes) == (ev.J, ev.J_stderr, ev.episodes)
        # The same stream, drawn independently of replay: the final policy of the record.
        policy = run.policy_at(iteration=run.n_iterations)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(run.config.seed, spawn_key=(run.n_iterations, 2))))
        returns = rollout(make_env(run.config.env), policy, ev.episodes, run.config.horizon, rng).returns(run.config.gamma)
        assert returns.mean() == ev.J
        other = replay.evaluate(run, 300, seed=5)
        assert other.matches_record is None and other.J != ev.J and other.episodes == 300


def test_policy_at_iteration_and_batch(recorded):
    path, live = recorded
    run = open_run(path)
    iterations = live.of(IterationDone)
    for k in (0, 1, 57, 123, 399):
        np.testing.assert_array_equal(run.policy_at(iteration=k).params, iterations[k].params_before)
        np.testing.assert_array_equal(run.batch(k).states, iterations[k].batch.states)
    np.testing.assert_array_equal(run.policy_at(iteration=400).params, iterations[-1].params_after)
    with pytest.raises(IndexError):
        run.policy_at(iteration=401)
    np.testing.assert_array_equal(run.J, [e.J for e in iterations])


def test_recheck_reports_tampering(tmp_path, recorded):
    _, live = recorded
    events = list(live.events)
    i = next(j for j, e in enumerate(events) if isinstance(e, SplitSearched) and e.result.found)
    s = events[i]
    p = s.result.test.rayleigh_p.copy()
    p[s.result.chosen] *= 1.5
    events[i] = dataclasses.replace(s, result=dataclasses.replace(s.result, test=dataclasses.replace(s.result.test, rayleigh_p=p)))
    path = tmp_path / "tampered.mcap"
    write(path, events)
    report = recheck(open_run(path))
    assert not report.ok
    tampered = [d for d in report.differences if d.iteration == s.iteration and "rayleigh_p" in d.path]
    assert tampered and tampered[0].kind == "value" and tampered[0].ulps > report.ulp_bound  # far beyond rounding
    # A changed reward changes the recomputed gradient.
    j = next(j for j, e in enumerate(live.events) if isinstance(e, IterationDone) and e.iteration == s.iteration)
    it = live.events[j]
    rewards = it.batch.rewards.copy()
    rewards[0, 0] += 1.0
    events = list(live.events)
    events[j] = dataclasses.replace(it, batch=dataclasses.replace(it.batch, rewards=rewards))
    path = tmp_path / "tampered2.mcap"
    write(path, events)
    report = recheck(open_run(path))
    assert any(d.iteration == s.iteration and "gradient" in d.path for d in report.differences)


def test_whatif_with_recorded_settings_reproduces_the_decision(recorded):
    path, live = recorded
    run = open_run(path)
    recorded_searches = live.of(SplitSearched)
    for index in range(len(recorded_searches)):
        w = whatif(run, index)
        r = recorded_searches[index].result
        assert w.result.chosen == r.chosen and w.same_candidates and len(w.flips) == 0
        np.testing.assert_array_equal(w.result.test.ci_low, r.test.ci_low)


def test_whatif_alpha_near_zero_and_supersets(recorded, tmp_path):
    path, live = recorded
    run = open_run(path)
    found = [i for i, s in enumerate(live.of(SplitSearched)) if s.result.found]
    for index in found:
        assert not whatif(run, index, alpha=1e-12).result.test.valid.any()
        w = whatif(run, index, all_states=True)
        rec = w.recorded
        best_recorded = (rec.norm_left + rec.norm_right)[rec.test.valid].max()
        best_all = (w.result.norm_left + w.result.norm_right)[w.result.test.valid].max()
        assert best_all >= best_recorded  # every recorded candidate is a visited state
    w = whatif(run, found[0], grid=40, alpha=0.2)
    plot_whatif(w, tmp_path / "w.png")
    assert (tmp_path / "w.png").read_bytes()[:4] == b"\x89PNG"
    resampled = whatif(run, found[0], candidates=200, seed=3)
    assert len(resampled.result.thresholds) == 200 and not resampled.same_candidates


def test_diff_same_and_different_seed(tmp_path):
    cfg = Config(env="lqr1d", algo="gaps", iterations=15, seed=0)
    for name, c in (("a", cfg), ("b", cfg), ("c", dataclasses.replace(cfg, seed=1))):
        rec = McapRecorder(tmp_path / f"{name}.mcap", command_line=[name])  # command lines differ: ignored
        train(c, rec)
        rec.close()
    assert diff(tmp_path / "a.mcap", tmp_path / "b.mcap").identical
    d = diff(tmp_path / "a.mcap", tmp_path / "c.mcap")
    assert not d.identical and d.iteration == 0 and d.config_differences == {"seed": [0, 1]}


def test_cut_short_recording_still_answers(tmp_path, recorded):
    path, live = recorded
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    run = open_run(cut)
    assert not run.complete and run.problem
    n = run.n_iterations
    assert 0 < n < MANY_SPLITS.iterations
    iterations = live.of(IterationDone)
    np.testing.assert_array_equal(run.policy_at(iteration=n - 1).params, iterations[n - 1].params_before)
    np.testing.assert_array_equal(run.policy_at(iteration=n).params, iterations[n - 1].params_after)
    assert all(s.iteration < n for s in run.splits)
    assert recheck(run).ok


def test_crc_corruption_names_where(tmp_path, recorded):
    data = bytearray(recorded[0].read_bytes())
    data[len(data) // 3] ^= 0x55
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # a flipped byte in a compressed chunk fails the CRC, or decompression itself (named as damage, with its offset)
    with pytest.raises(RecordingError, match=r"CRC check failed (in the chunk at offset \d+|after \d+ complete iterations|in "
                                             r"the summary)|chunk at offset \d+: damaged"):
        run = open_run(bad)  # the damaged chunk may be one open() does not read...
        recheck(run)  # ...but re-checking reads every iteration
        for k in range(run.n_iterations):
            run.iteration(k)


def _raw_mcap(path, messages):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="gaps", library="test")
        channels = {}
        for topic, msg in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "protobuf", register_schema(w, type(msg)))
            w.add_message(channels[topic], log_time=0, data=msg.SerializeToString(), publish_time=0)
        w.finish()


def test_foreign_newer_crafted_and_missing_topic_files(tmp_path, recorded):
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 this is a zip file")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_run(foreign)
    started = next(e for e in recorded[1].events if isinstance(e, RunStarted))
    from recorders import codec

    newer = codec.encode_run_started(started, "<f8", 1)
    newer.format_version = 99
    _raw_mcap(tmp_path / "newer.mcap", [("/run/started", newer)])
    with pytest.raises(RecordingError, match="newer"):
        open_run(tmp_path / "newer.mcap")
    crafted = codec.encode_run_started(started, "<f8", 1)
    crafted.initial_params.CopyFrom(CLASSES["Array"](dtype="<f8", shape=[1 << 40, 1 << 30], data=b"\0" * 8))
    _raw_mcap(tmp_path / "crafted.mcap", [("/run/started", crafted)])
    with pytest.raises(RecordingError, match="exceeds"):
        open_run(tmp_path / "crafted.mcap")
    _raw_mcap(tmp_path / "other.mcap", [("/iteration/scalars", CLASSES["IterationScalars"](iteration=0))])
    with pytest.raises(RecordingError, match="missing|/run/started"):
        open_run(tmp_path / "other.mcap")
    garbage = CLASSES["Array"](dtype="<f8", shape=[2], data=encode_array(np.zeros(2)).data)
    _raw_mcap(tmp_path / "mismatch.mcap", [("/run/started", garbage)])  # wrong message type on the topic
    with pytest.raises(RecordingError):
        open_run(tmp_path / "mismatch.mcap")


def test_sample_recording_rechecks_cleanly():
    report = recheck(open_run(SAMPLE))
    assert report.ok and report.expansions >= 2


def gaps_cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env=env)


def test_cli_replay_commands(recorded, tmp_path):
    path = str(recorded[0])
    info = json.loads(gaps_cli("replay", "info", path, "--json").stdout)
    assert info["iterations"] == 400 and info["complete"] and len(info["expansions_at"]) == info["epochs"] - 1
    for e in range(info["epochs"]):
        out = gaps_cli("replay", "policy", path, "--epoch", str(e), "--json")
        assert out.returncode == 0
        d = json.loads(out.stdout)
        assert set(d) == {"iteration", "sigma", "regions"} and len(d["regions"]) == e + 1
        lows = sorted((r["low"][0] is not None, r["low"][0] or 0) for r in d["regions"])
        highs = sorted((r["high"][0] is None, r["high"][0] or 0) for r in d["regions"])
        assert sum(r["low"] == [None] for r in d["regions"]) == 1 and sum(r["high"] == [None] for r in d["regions"]) == 1
        assert [v for _, v in lows][1:] == [v for _, v in highs][:-1]  # the intervals tile the line
        for r in d["regions"]:
            assert set(r) == {"low", "high", "theta"} and len(r["theta"]) == 1
    assert gaps_cli("replay", "recheck", path).returncode == 0
    ev = json.loads(gaps_cli("replay", "evaluate", path, "--epoch", "0", "--episodes", "500", "--seed", "1", "--json").stdout)
    assert ev["episodes"] == 500 and ev["ci95"][0] < ev["J"] < ev["ci95"][1] and ev["matches_record"] is None
    default = gaps_cli("replay", "evaluate", path, "--json")  # the final policy on the run's own stream
    assert default.returncode == 0 and json.loads(default.stdout)["matches_record"] is True
    wi = gaps_cli("replay", "whatif", path, "--search", "0", "--alpha", "0.2", "--plot", str(tmp_path / "p.png"))
    assert wi.returncode == 0 and (tmp_path / "p.png").exists()
    assert gaps_cli("replay", "diff", path, path).returncode == 0
    for bad in (["replay", "info", str(tmp_path / "nope.mcap")], ["replay", "policy", path, "--epoch", "99"],
                ["replay", "policy", path], ["replay", "whatif", path, "--search", "999"]):
        result = gaps_cli(*bad)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, (bad, result.stderr)
        assert "Traceback" not in result.stderr


def test_cli_recheck_fails_on_tampered_file(tmp_path, recorded):
    _, live = recorded
    events = list(live.events)
    i = next(j for j, e in enumerate(events) if isinstance(e, SplitSearched) and e.result.found)
    s = events[i]
    events[i] = dataclasses.replace(s, result=dataclasses.replace(s.result, chosen=(s.result.chosen + 1) % len(s.result.thresholds)))
    write(tmp_path / "t.mcap", events)
    result = gaps_cli("replay", "recheck", str(tmp_path / "t.mcap"))
    assert result.returncode == 1 and "1 decision differs" in result.stdout
    assert f"decision: iteration {s.iteration}: split search: search 0.result.chosen:" in result.stdout


def _tampered(live, tmp_path, name, change) -> "RecheckReport":
    events = list(live.events)
    change(events)
    path = tmp_path / f"{name}.mcap"
    write(path, events)
    return recheck(open_run(path))


def test_recheck_catches_settings_history_and_split_tampering(tmp_path, recorded):
    _, live = recorded
    searches = [j for j, e in enumerate(live.events) if isinstance(e, SplitSearched)]
    plain = next(j for j, e in enumerate(live.events) if isinstance(e, IterationDone)
                 and e.iteration not in {live.events[i].iteration for i in searches})

    def alpha(events):
        s = events[searches[0]]
        events[searches[0]] = dataclasses.replace(s, settings=dataclasses.replace(s.settings, alpha=0.5))

    def params(events):
        it = events[plain]
        events[plain] = dataclasses.replace(it, params_after=it.params_after + 1e-9)

    def actions(events):
        it = events[plain]
        a = it.batch.actions.copy()
        a[3, 2] += 0.1
        events[plain] = dataclasses.replace(it, batch=dataclasses.replace(it.batch, actions=a))

    def replicated(events):
        j = next(j for j, e in enumerate(events) if isinstance(e, SplitApplied))
        s = events[j]
        events[j] = dataclasses.replace(s, params_replicated=s.params_replicated * 2, new_region=s.new_region + 1)

    for name, change, where in (("alpha", alpha, "alpha"), ("params", params, "params_after"),
                                ("actions", actions, "gradient"), ("replicated", replicated, "params_replicated")):
        report = _tampered(live, tmp_path, name, change)
        assert not report.ok and any(where in d.path for d in report.differences), (name, report.differences[:3])


def test_flipped_bytes_never_escape_as_tracebacks(tmp_path, recorded):
    """Any single flipped byte: a clear RecordingError, or a file that still reads and rechecks."""
    data = recorded[0].read_bytes()
    rng = np.random.default_rng(np.random.SeedSequence(21))
    path = tmp_path / "flip.mcap"
    outcomes = {"error": 0, "ok": 0}
    for offset in rng.integers(0, len(data), 40):
        flipped = bytearray(data)
        flipped[offset] ^= 0xFF
        path.write_bytes(bytes(flipped))
        try:
            run = open_run(path)
            run.policy_at(iteration=run.n_iterations)
            run.searches
            outcomes["ok"] += 1
        except RecordingError:
            outcomes["error"] += 1
    assert outcomes["error"] > 0


def test_cut_before_the_first_iteration_and_empty_runs(tmp_path, recorded):
    data = recorded[0].read_bytes()
    empty = 0
    for size in range(2000, 12000, 500):
        cut = tmp_path / f"cut{size}.mcap"
        cut.write_bytes(data[:size])
        try:
            run = open_run(cut)
        except RecordingError as e:
            assert "/run/started" in str(e)  # cut before the run's start
            continue
        assert not run.complete and run.n_iterations <= 1
        if run.n_iterations == 0:  # the run started, no iteration completed: the initial policy
            empty += 1
            np.testing.assert_array_equal(run.policy_at(iteration=0).params, run.started.initial_params)
            np.testing.assert_array_equal(run.policy_at(epoch=0).params, run.started.initial_params)
            assert info_dict(run)["iterations"] == 0
    assert empty > 0


def test_searches_list_and_info_count(recorded):
    path, live = recorded
    searched = live.of(SplitSearched)
    listed = json.loads(gaps_cli("replay", "searches", str(path), "--json").stdout)
    assert [r["search"] for r in listed] == list(range(len(searched)))
    for row, s in zip(listed, searched):
        r = s.result
        assert (row["iteration"], row["epoch"], row["region"], row["axis"]) == (s.iteration, s.epoch, r.region, r.axis)
        assert row["candidates"] == len(r.thresholds) and row["valid"] == int(r.test.valid.sum())
        assert row["chosen_threshold"] == (r.threshold if r.found else None)
        assert row["p_chosen"] == (float(r.test.rayleigh_p[r.chosen]) if r.found else None)
    assert json.loads(gaps_cli("replay", "info", str(path), "--json").stdout)["searches"] == len(searched)
    text = gaps_cli("replay", "searches", str(path)).stdout.splitlines()
    assert text[0].split()[:3] == ["search", "iteration", "epoch"] and len(text) == len(searched) + 1
    # `whatif --search N` is the search of row N
    w = whatif(open_run(path), 3)
    assert (w.iteration, w.region, w.axis) == (listed[3]["iteration"], listed[3]["region"], listed[3]["axis"])


def test_run_data_are_properties_and_match_train(recorded):
    path, live = recorded
    run = open_run(path)
    result_J = np.array([e.J for e in live.of(IterationDone)])
    assert isinstance(run.J, np.ndarray) and np.array_equal(run.J, result_J)  # as TrainResult.J: an array
    assert run.J is run.J and run.searches is run.searches  # read once
    assert len(run.searches) == len(live.of(SplitSearched))
    assert repr(run).startswith("Run(many.mcap: gaps on lqr1d, seed 2, 400 iterations, ")
    e = run.epochs[1]
    assert repr(e) == (f"Epoch(1: iterations {e.first_iteration}..{e.last_iteration}, 2 regions, "
                       f"{'ended by a split' if e.ended_by_split else 'the last epoch'})")


def test_policy_predict_one_state_or_a_batch(recorded):
    path, _ = recorded
    policy = open_run(path).policy_at(epoch=2)
    states = np.linspace(-5, 5, 7)[:, None]
    batch = policy.predict(states)
    assert batch.shape == (7, 1)
    np.testing.assert_array_equal(batch, policy.theta[policy.partition.locate(states)])
    np.testing.assert_array_equal(policy.predict(states[2]), batch[2])  # one state (dS,) -> (dA,)
    np.testing.assert_array_equal(policy.predict(float(states[2, 0])), batch[2])  # a number when dS = 1
    rng = np.random.default_rng(0)
    drawn = policy.predict(np.zeros((20000, 1)), deterministic=False, rng=rng)
    assert abs(drawn.mean() - policy.predict(0.0)[0]) < 0.02 and abs(drawn.std() - policy.sigma) < 0.01
    with pytest.raises(ValueError):
        policy.predict(states, deterministic=False)  # no hidden global random state
    with pytest.raises(ValueError):
        policy.predict(np.zeros((3, 2)))
    text = repr(policy)
    assert text.startswith("PiecewisePolicy(3 regions of a 1-D state, Gaussian means (dA=1), sigma=0.3162, theta=[[")
    assert "\n" not in text and len(text) < 200


def test_export_rows_are_the_live_iterations(recorded, tmp_path):
    """`gaps replay export` (CSV and Parquet) and `Run.scalars()`: one row per iteration, equal
    to what training emitted; an existing file is refused, a missing folder is one clean line."""
    import pandas as pd  # noqa: PLC0415 - third-party, only this test

    path, live = recorded
    done = [e for e in live.events if isinstance(e, IterationDone)]
    split_at = {e.iteration for e in live.events if isinstance(e, SplitApplied)}
    want = pd.DataFrame({
        "iteration": [e.iteration for e in done], "epoch": [e.epoch for e in done], "J": [e.J for e in done],
        "J_stderr": [e.J_stderr for e in done], "grad_norm": [e.grad_norm for e in done],
        "convergence_statistic": [e.convergence_statistic for e in done], "step_size": [e.step_size for e in done],
        "regions": [e.n_regions_before for e in done], "parameters": [len(e.params_before) for e in done],
        "split": [e.iteration in split_at for e in done],
    })
    csv_path, parquet_path = tmp_path / "it.csv", tmp_path / "it.parquet"
    assert gaps_cli("replay", "export", str(path), "--csv", str(csv_path)).returncode == 0
    assert gaps_cli("replay", "export", str(path), "--parquet", str(parquet_path)).returncode == 0
    with replay.open(path) as run:
        frame = run.scalars()
    for got in (frame, pd.read_csv(csv_path), pd.read_parquet(parquet_path)):
        pd.testing.assert_frame_equal(got[list(want.columns)], want, check_exact=True, check_dtype=False)
    before = csv_path.read_bytes()
    again = gaps_cli("replay", "export", str(path), "--csv", str(csv_path))
    assert again.returncode == 2 and "exists" in again.stderr and csv_path.read_bytes() == before
    nowhere = gaps_cli("replay", "export", str(path), "--csv", str(tmp_path / "no" / "such" / "it.csv"))
    assert nowhere.returncode == 2 and len(nowhere.stderr.strip().splitlines()) == 1, nowhere.stderr
    assert "error: :" not in nowhere.stderr and "Traceback" not in nowhere.stderr, nowhere.stderr


@pytest.mark.parametrize("flag", ["--csv", "--parquet", "-o"])
@pytest.mark.parametrize("onto", ["itself", "another record"])
def test_an_export_or_view_never_replaces_a_record(recorded, tmp_path, flag, onto):
    """`replay export RUN.mcap --csv RUN.mcap --force` (or to-rerun -o onto a record) replaced the
    record with a table or a view: a mistyped output name cost the run."""
    path, _ = recorded
    source = tmp_path / "run.mcap"
    source.write_bytes(path.read_bytes())
    target = source if onto == "itself" else tmp_path / "other.mcap"
    if onto != "itself":
        target.write_bytes(path.read_bytes()[:-4000])  # a record (cut short, as a running one)
    before = {p: p.read_bytes() for p in (source, target)}
    command = ["to-rerun", str(source), "-o", str(target)] if flag == "-o" else ["export", str(source), flag, str(target)]
    done = gaps_cli("replay", *command, "--force")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "is a record" in done.stderr and "Traceback" not in done.stderr
    assert {p: p.read_bytes() for p in (source, target)} == before
