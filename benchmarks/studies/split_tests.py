"""The split-test study of issue 11 (docs/split-test-study.md): calibration, power, final J.

    .venv/bin/python benchmarks/studies/split_tests.py run [--out DIR] [--envs lqr1d,lqr2d,minigolf] [--seeds 0-4]
    .venv/bin/python benchmarks/studies/split_tests.py report [--out DIR] > tables.md

`run` trains every (env, test, stop rule, seed) of the matrix below sequentially (one process,
one core: set OMP/OPENBLAS threads to 1 before numpy loads), records each run to DIR, and
analyses it with the replay tools before deleting the record (they are large): the recorded
final evaluation, `calibrate` (sign-flip null, 200 draws, seed 0) of the run's own test, and
`truth` (fresh episodes) on a subset of its searches, on which every test of the matrix is also
re-decided with the recorded candidates (a paired comparison of the tests on the same
searches). One JSON per run goes to DIR/results; runs whose JSON exists are skipped, so the
study can be resumed. `report` aggregates the JSONs into the markdown tables of the doc.

Equivalent command lines of one run (what the in-process calls do):

    gaps train --env lqr1d --algo gaps --optimizer adam --step-size 0.01 --iterations 2000 \\
        --max-splits 15 --expansion-retries 0 --split-test inner-product --split-correction holm \\
        --seed 0 --no-rerun --out DIR/run.mcap
    gaps replay calibrate DIR/run.mcap --draws 200 --seed 0 --json
    gaps replay truth DIR/run.mcap --search K --episodes 20000 --json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

import replay  # noqa: E402
from gaps import Config, train  # noqa: E402
from gaps.envs import make_env  # noqa: E402
from gaps.lqr_exact import best_linear_policy  # noqa: E402
from gaps.split_test import decide  # noqa: E402
from recorders.mcap_recorder import McapRecorder  # noqa: E402
from replay.calibrate import calibrate, search_gradients  # noqa: E402
from replay.truth import search_truth  # noqa: E402

TESTS = [("angles", "none"), ("angles", "holm"), ("inner-product", "none"), ("inner-product", "holm"),
         ("inner-product", "bh")]
STOPS = {"paper": 0, "retries": 1000}  # --expansion-retries
ENVS = {
    # The issue's target setting for lqr1d; lqr2d the same; Minigolf its preset (constant step 0.01).
    "lqr1d": dict(env="lqr1d", optimizer="adam", step_size=0.01, iterations=2000, max_splits=15),
    "lqr2d": dict(env="lqr2d", optimizer="adam", step_size=0.01, iterations=2000, max_splits=15),
    "minigolf": dict(env="minigolf", iterations=1000, max_splits=15),
    # Diagnostic: the lqr1d target setting with 10x the trajectories per iteration (paper stop rule only).
    "lqr1d-n1000": dict(env="lqr1d", batch=1000, optimizer="adam", step_size=0.01, iterations=2000, max_splits=15),
}
STOPS_OF = {"lqr1d-n1000": ("paper",)}
# Cut to keep the study within ~2 hours of one core on a shared machine: Minigolf and the
# diagnostic train with three of the tests (every test is still re-decided on their truth searches).
TESTS_OF = {env: [("angles", "none"), ("inner-product", "none"), ("inner-product", "holm")]
            for env in ("minigolf", "lqr1d-n1000")}
TRUTH = {"lqr1d": (10, 20_000), "lqr2d": (10, 20_000), "minigolf": (4, 10_000), "lqr1d-n1000": (4, 20_000)}


def run_name(env: str, test: str, correction: str, stop: str, seed: int) -> str:
    return f"{env}-{test}-{correction}-{stop}-seed{seed}"


def truth_subset(run, count: int) -> list[int]:
    """Up to count/2 searches with a valid candidate and the rest without, evenly spaced in each group."""
    searches = run.searches
    found = [i for i, s in enumerate(searches) if s.result.found]
    other = [i for i, s in enumerate(searches) if not s.result.found]

    def spread(xs, k):
        if len(xs) <= k:
            return xs
        return [xs[int(j)] for j in np.linspace(0, len(xs) - 1, k).round()]

    a = spread(found, count // 2)
    b = spread(other, count - len(a))
    if len(b) < count - len(a):  # few searches without a valid candidate: take more with one
        a = spread(found, count - len(b))
    return sorted(a + b)


def analyse(path: Path, env: str, truth_count: int, episodes: int) -> dict:
    run = replay.open(path)
    c = run.config
    out: dict = {"iterations": run.n_iterations, "searches": len(run.searches), "splits": len(run.splits)}
    ev = run.evaluation
    out["J"], out["J_ci95"] = ev.J, [ev.ci95_low, ev.ci95_high]
    out["parameters"] = int(run.params_at(run.n_iterations).size)
    out["expansion_stopped"] = run.finished.expansion_stopped if run.finished else None
    if c.env.startswith("lqr"):
        _, best = best_linear_policy(make_env(c.env), c.sigma, c.horizon, c.gamma)
        out["J_best_linear"] = best
        out["gap_to_best_linear"] = (best - ev.J) / abs(best)
    t0 = time.perf_counter()
    cal = calibrate(run, "sign-flip", 200, 0)
    out["calibrate_seconds"] = time.perf_counter() - t0
    out["calibrate"] = cal.summary()
    out["calibrate_null_search_rates"] = [x.null_found_rate for x in cal.searches]
    t0 = time.perf_counter()
    per_search = []
    for index in truth_subset(run, truth_count):
        s = run.searches[index]
        t = search_truth(run, index, episodes)
        g = search_gradients(run, s)
        decisions = {}
        for test, correction in TESTS:
            settings = replace(s.settings, test=test, correction=correction)
            decisions[f"{test}/{correction}"] = decide(g.left, g.right, g.zero_left, g.zero_right, settings).tolist()
        per_search.append({
            "search": index, "iteration": s.iteration, "found": s.result.found, "chosen": s.result.chosen,
            "chosen_rank": t.chosen_rank, "chosen_indistinguishable_from_best": t.chosen_indistinguishable_from_best,
            "opposite": [x.opposite for x in t.candidates], "improvement": [x.improvement for x in t.candidates],
            "decisions": decisions,
        })
    out["truth_seconds"] = time.perf_counter() - t0
    out["truth"] = per_search
    run.close()
    return out


def cmd_run(args) -> int:
    out = Path(args.out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    seeds = _seeds(args.seeds)
    for env in args.envs.split(","):
        for stop in STOPS_OF.get(env, tuple(STOPS)):
            retries = STOPS[stop]
            for test, correction in TESTS_OF.get(env, TESTS):
                for seed in seeds:
                    name = run_name(env, test, correction, stop, seed)
                    result = out / "results" / f"{name}.json"
                    if result.exists():
                        continue
                    config = Config(algo="gaps", seed=seed, split_test=test, split_correction=correction,
                                    expansion_retries=retries, **ENVS[env])
                    path = out / f"{name}.mcap"
                    t0 = time.perf_counter()
                    rec = McapRecorder(path, force=True, command_line=["benchmarks/studies/split_tests.py", name])
                    try:
                        train(config, rec)
                    finally:
                        rec.close()
                    seconds = time.perf_counter() - t0
                    d = {"name": name, "env": env, "test": test, "correction": correction, "stop": stop,
                         "seed": seed, "config": config.resolved().to_dict(), "train_seconds": seconds,
                         **analyse(path, env, *TRUTH[env])}
                    path.unlink()
                    result.write_text(json.dumps(d, indent=1, allow_nan=True))
                    print(f"{name}: J {d['J']:.4g}, {d['splits']} splits, {d['searches']} searches, "
                          f"train {seconds:.0f} s, calibrate {d['calibrate_seconds']:.0f} s, "
                          f"truth {d['truth_seconds']:.0f} s", flush=True)
    return 0


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _load(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))]


def _fmt(x, spec=".3f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def calibration_figures(rs: list[dict]) -> dict:
    """The calibration figures of a group of runs' `calibrate` summaries, pooled."""
    cal = [r["calibrate"] for r in rs]
    tested = sum(c["candidates_tested"] for c in cal)
    valid = sum(c["valid"] for c in cal)
    null_valid = sum(c["null_valid_rate"] * c["candidates_tested"] for c in cal if c["candidates_tested"])
    rates = [x for r in rs for x in r["calibrate_null_search_rates"]]
    observed = sum(c["searches_with_valid"] for c in cal)
    expected = sum(c["null_expected"] for c in cal)
    sd = np.sqrt(sum(c["null_sd"] ** 2 for c in cal))
    return {"tested": tested, "valid_rate": valid / tested if tested else None,
            "null_valid_rate": null_valid / tested if tested else None, "searches": sum(c["searches"] for c in cal),
            "null_search_rate": float(np.mean(rates)) if rates else None,
            "null_search_rate_max": max(rates) if rates else None, "observed": observed, "expected": expected,
            "z": (observed - expected) / sd if sd > 0 else float("nan")}


def power_figures(searches: list[dict], key: str) -> dict:
    """Power, false valid rate, searches found and precision of decisions `key` on truth searches."""
    opp = np.concatenate([np.array(s["opposite"]) for s in searches])
    valid = np.concatenate([np.array(s["decisions"][key], dtype=bool) for s in searches])
    yes, no = opp == "yes", opp == "no"
    found = [any(s["decisions"][key]) for s in searches]
    has_opp = [("yes" in s["opposite"]) for s in searches]
    return {"counts": f"{int(yes.sum())} / {int(no.sum())} / {int((opp == 'undetermined').sum())}",
            "power": valid[yes].mean() if yes.any() else None, "false_valid": valid[no].mean() if no.any() else None,
            "found": f"{sum(f and h for f, h in zip(found, has_opp))} of {sum(has_opp)}",
            "precision": valid[yes].sum() / valid.sum() if valid.any() else None}


def cmd_report(args) -> int:
    rows = _load(Path(args.out))
    if not rows:
        print("no results", file=sys.stderr)
        return 1
    envs = [e for e in ENVS if any(r["env"] == e for r in rows)]
    alpha = rows[0]["config"]["alpha"]
    print(f"## (a) Calibration under the sign-flip null (alpha = {alpha}, 200 draws per search)\n")
    print("Per test, pooled over the 5 seeds and both stop rules: candidates tested, valid per tested candidate "
          "observed and under the null, searches, the null's P(a search finds a valid candidate) (mean over "
          "searches), and searches with a valid candidate observed vs expected under the null (z).\n")
    print("| env | test | candidates | valid rate | null valid rate | searches | null P(search valid) | with valid: observed / null (z) |")
    print("|---|---|---|---|---|---|---|---|")
    for env in envs:
        for test, correction in TESTS:
            rs = [r for r in rows if r["env"] == env and (r["test"], r["correction"]) == (test, correction)]
            if not rs:
                continue
            f = calibration_figures(rs)
            print(f"| {env} | {test}/{correction} | {f['tested']} | {_fmt(f['valid_rate'], '.4f')} | "
                  f"{_fmt(f['null_valid_rate'], '.4f')} | {f['searches']} | {_fmt(f['null_search_rate'])} | "
                  f"{f['observed']} / {f['expected']:.1f} ({_fmt(f['z'], '+.2f')}) |")
    print("\n## (b) Power against truth (fresh episodes) on the recorded searches\n")
    print("Every test re-decided on the same truth-evaluated searches (all runs of the env): P(valid | truly "
          "opposite), P(valid | truly not opposite), searches with a valid candidate among those with a truly "
          "opposite one, and the fraction of valid candidates that are truly opposite.\n")
    print("| env | test | truth searches | candidates opposite / not / undetermined | power | false valid rate | searches found | valid truly opposite |")
    print("|---|---|---|---|---|---|---|---|")
    for env in envs:
        searches = [s for r in rows if r["env"] == env for s in r["truth"]]
        if not searches:
            continue
        for test, correction in TESTS:
            key = f"{test}/{correction}"
            f = power_figures(searches, key)
            print(f"| {env} | {key} | {len(searches)} | {f['counts']} | {_fmt(f['power'])} | {_fmt(f['false_valid'])} | "
                  f"{f['found']} | {_fmt(f['precision'])} |")
    print("\nThe recorded choices (each run's own test and the paper's selection by ||g_l|| + ||g_r||): true "
          "improvement rank of the chosen candidate among its search's candidates.\n")
    print("| env | test | chosen | rank 1 | within CI of the best | median rank |")
    print("|---|---|---|---|---|---|")
    for env in envs:
        for test, correction in TESTS:
            rs = [r for r in rows if r["env"] == env and (r["test"], r["correction"]) == (test, correction)]
            ranks = [s["chosen_rank"] for r in rs for s in r["truth"] if s["chosen_rank"] is not None]
            best = [s["chosen_indistinguishable_from_best"] for r in rs for s in r["truth"] if s["chosen_rank"] is not None]
            if ranks:
                print(f"| {env} | {test}/{correction} | {len(ranks)} | {sum(x == 1 for x in ranks)} | {sum(best)} | "
                      f"{float(np.median(ranks)):.0f} |")
    print("\n## (c) Final J (recorded evaluation, 10000 fresh episodes) and parameters\n")
    print("Per run: J of the final policy (gap to the exact best linear J for LQR), parameters, splits.\n")
    for env in envs:
        best = next((r.get("J_best_linear") for r in rows if r["env"] == env and "J_best_linear" in r), None)
        head = f"### {env}" + (f" (exact best linear J = {best:.4f})" if best is not None else "")
        print(head + "\n")
        print("| test | stop rule | J per seed | gap to best linear per seed | parameters per seed | within 5% |")
        print("|---|---|---|---|---|---|")
        for stop in STOPS:
            for test, correction in TESTS:
                rs = sorted((r for r in rows if r["env"] == env and r["stop"] == stop
                             and (r["test"], r["correction"]) == (test, correction)), key=lambda r: r["seed"])
                if not rs:
                    continue
                js = ", ".join(f"{r['J']:.2f}" for r in rs)
                params = ", ".join(str(r["parameters"]) for r in rs)
                if best is not None:
                    gaps_ = ", ".join(f"{100 * r['gap_to_best_linear']:.1f}%" for r in rs)
                    within = f"{sum(r['gap_to_best_linear'] <= 0.05 for r in rs)} of {len(rs)}"
                else:
                    gaps_, within = "", ""
                print(f"| {test}/{correction} | {stop} | {js} | {gaps_} | {params} | {within} |")
        print()
    total = sum(r["train_seconds"] + r["calibrate_seconds"] + r["truth_seconds"] for r in rows)
    print(f"Compute: {len(rows)} runs, {total / 60:.0f} min in total (training, calibration, truth).")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", default="/tmp/split-test-study")
    r.add_argument("--envs", default=",".join(ENVS))
    r.add_argument("--seeds", default="0-4")
    p = sub.add_parser("report")
    p.add_argument("--out", default="/tmp/split-test-study")
    args = parser.parse_args(argv)
    return cmd_run(args) if args.command == "run" else cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
