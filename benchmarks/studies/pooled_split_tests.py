"""The pooled split-test study of issue 22 (docs/split-test-study.md, "Pooled searches").

    .venv/bin/python benchmarks/studies/pooled_split_tests.py run [--out DIR] [--envs lqr1d,lqr2d,minigolf]
        [--seeds 0-4] [--windows 1,5,10,20]
    .venv/bin/python benchmarks/studies/pooled_split_tests.py report [--out DIR] > tables.md

`run` trains every (env, window K, seed) with the inner-product test (no correction) and the
paper's stop rule (no retries), sequentially in one process (one core), records each run to DIR
(every batch kept), and analyses it with the replay tools before deleting the record: the
recorded final evaluation; every pooled search's window and ESS; `calibrate` (sign-flip null,
200 draws, seed 0) of the run's own test; and `truth` (fresh episodes) on a subset of its
searches (as in `split_tests.py`), on which the inner-product test is re-decided with every
window of the matrix on the recorded candidates (`whatif --split-window`: a paired comparison
of the windows on the same searches). One JSON per run goes to DIR/results; runs whose JSON
exists are skipped, so the study can be resumed. `report` aggregates them into the doc's tables.

Equivalent command lines of one run:

    gaps train --env lqr1d --algo gaps --optimizer adam --step-size 0.01 --iterations 2000 \\
        --max-splits 15 --expansion-retries 0 --split-test inner-product --split-window 10 \\
        --seed 0 --no-rerun --out DIR/run.mcap
    gaps replay calibrate DIR/run.mcap --draws 200 --seed 0 --json
    gaps replay truth DIR/run.mcap --search S --episodes 20000 --json
    gaps replay whatif DIR/run.mcap --search S --split-window W --json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

import replay  # noqa: E402
from gaps import Config, train  # noqa: E402
from gaps.envs import make_env  # noqa: E402
from gaps.lqr_exact import best_linear_policy  # noqa: E402
from recorders.mcap_recorder import McapRecorder  # noqa: E402
from replay.calibrate import calibrate  # noqa: E402
from replay.truth import search_truth  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from split_tests import _fmt, _seeds, calibration_figures, power_figures, truth_subset  # noqa: E402

ENVS = {  # the issue's target settings
    "lqr1d": dict(env="lqr1d", optimizer="adam", step_size=0.01, iterations=2000, max_splits=15),
    "lqr2d": dict(env="lqr2d", optimizer="adam", step_size=0.01, iterations=2000, max_splits=15),
    "minigolf": dict(env="minigolf", iterations=1000, max_splits=15),
}
WINDOWS = (1, 5, 10, 20)
TRUTH = {"lqr1d": (10, 20_000), "lqr2d": (10, 20_000), "minigolf": (4, 10_000)}
TARGETS = {"lqr1d": ("within 5% of J* in >= 4 of 5", 0.05, 4), "lqr2d": ("within 20% of J* in >= 3 of 5", 0.20, 3),
           "minigolf": ("mean J >= -6.2 (the paper's)", -6.2, None)}
PAPER_PARAMETERS = {"lqr1d": 10, "lqr2d": 14, "minigolf": 6}  # Table 1, GAPS


def run_name(env: str, window: int, seed: int) -> str:
    return f"{env}-inner-product-window{window}-seed{seed}"


def analyse(path: Path, env: str, windows: tuple[int, ...], truth_count: int, episodes: int) -> dict:
    run = replay.open(path)
    c = run.config
    out: dict = {"iterations": run.n_iterations, "searches": len(run.searches), "splits": len(run.splits),
                 "attempts": len({s.iteration for s in run.searches})}
    ev = run.evaluation
    out["J"], out["J_ci95"] = ev.J, [ev.ci95_low, ev.ci95_high]
    out["parameters"] = int(run.params_at(run.n_iterations).size)
    out["expansion_stopped"] = run.finished.expansion_stopped if run.finished else None
    if c.env.startswith("lqr"):
        _, best = best_linear_policy(make_env(c.env), c.sigma, c.horizon, c.gamma)
        out["J_best_linear"] = best
        out["gap_to_best_linear"] = (best - ev.J) / abs(best)
    out["pools"] = [{"iteration": s.iteration, "pooled": len(s.result.pool.iterations),
                     "available": len(s.result.pool.window_ess), "ess": s.result.pool.ess,
                     "ess_fraction": s.result.pool.ess / s.result.pool.trajectories}
                    for s in run.searches if s.result.pool is not None]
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
        decisions, pooled = {}, {}
        for w in windows:
            what = replay.whatif(run, index, window=w, split_test="inner-product", correction="none")
            decisions[str(w)] = what.result.test.valid.tolist()
            pooled[str(w)] = len(what.pooled_iterations) or 1
        first = t.candidates[0] if t.candidates else None
        region = run.params_at(s.iteration).reshape(-1, run.started.params_per_region)[s.result.region]
        per_search.append({
            "search": index, "iteration": s.iteration, "found": s.result.found, "chosen": s.result.chosen,
            "region": s.result.region, "theta": region.tolist(),
            "convergence_statistic": run.iteration(s.iteration).convergence_statistic,
            # E g_l + E g_r is the region's true gradient, the same for every candidate
            "parent_gradient": None if first is None else (first.mean_left + first.mean_right).tolist(),
            "parent_se": None if first is None else (first.se_left + first.se_right).tolist(),
            "batch_ess": None if s.result.pool is None else s.result.pool.batch_ess.tolist(),
            "chosen_rank": t.chosen_rank, "chosen_indistinguishable_from_best": t.chosen_indistinguishable_from_best,
            "opposite": [x.opposite for x in t.candidates], "improvement": [x.improvement for x in t.candidates],
            "decisions": decisions, "pooled": pooled,
        })
    out["truth_seconds"] = time.perf_counter() - t0
    out["truth"] = per_search
    run.close()
    return out


def cmd_run(args) -> int:
    out = Path(args.out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    windows = tuple(int(w) for w in args.windows.split(","))
    for env in args.envs.split(","):
        for window in windows:
            for seed in _seeds(args.seeds):
                name = run_name(env, window, seed)
                result = out / "results" / f"{name}.json"
                if result.exists():
                    continue
                config = Config(algo="gaps", seed=seed, split_test="inner-product", split_window=window,
                                expansion_retries=0, **ENVS[env])
                path = out / f"{name}.mcap"
                t0 = time.perf_counter()
                rec = McapRecorder(path, force=True, command_line=["benchmarks/studies/pooled_split_tests.py", name])
                try:
                    train(config, rec)
                finally:
                    rec.close()
                seconds = time.perf_counter() - t0
                d = {"name": name, "env": env, "window": window, "seed": seed, "config": config.resolved().to_dict(),
                     "train_seconds": seconds, **analyse(path, env, windows, *TRUTH[env])}
                path.unlink()
                result.write_text(json.dumps(d, indent=1, allow_nan=True))
                print(f"{name}: J {d['J']:.4g}, {d['splits']} splits, {d['searches']} searches, train {seconds:.0f} s, "
                      f"calibrate {d['calibrate_seconds']:.0f} s, truth {d['truth_seconds']:.0f} s", flush=True)
    return 0


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _load(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))]


def cmd_report(args) -> int:
    rows = _load(Path(args.out))
    if not rows:
        print("no results", file=sys.stderr)
        return 1
    envs = [e for e in ENVS if any(r["env"] == e for r in rows)]
    windows = sorted({r["window"] for r in rows})
    alpha = rows[0]["config"]["alpha"]
    print(f"### (a) Calibration under the sign-flip null (inner-product test, alpha = {alpha}, 200 draws per search)\n")
    print("Per window K, pooled over the 5 seeds: candidates tested, valid per tested candidate observed and "
          "under the null, searches, the null's P(a search finds a valid candidate) (mean and largest over "
          "searches), and searches with a valid candidate observed vs expected under the null (z).\n")
    print("| env | K | candidates | valid rate | null valid rate | searches | null P(search valid): mean / max "
          "| with valid: observed / null (z) |")
    print("|---|---|---|---|---|---|---|---|")
    for env in envs:
        for w in windows:
            rs = [r for r in rows if r["env"] == env and r["window"] == w]
            if not rs:
                continue
            f = calibration_figures(rs)
            print(f"| {env} | {w} | {f['tested']} | {_fmt(f['valid_rate'], '.4f')} | {_fmt(f['null_valid_rate'], '.4f')} | "
                  f"{f['searches']} | {_fmt(f['null_search_rate'])} / {_fmt(f['null_search_rate_max'])} | "
                  f"{f['observed']} / {f['expected']:.1f} ({_fmt(f['z'], '+.2f')}) |")
    print("\nThe pools of the runs' searches: how many batches they pooled (of those the window held), the "
          "effective sample size as a fraction of the pooled trajectories, and how often the ESS floor (0.5) "
          "shortened a pool.\n")
    print("| env | K | searches | batches pooled: median (min-max) | ESS / trajectories: median, 10th pct, min "
          "| shortened by the floor |")
    print("|---|---|---|---|---|---|")
    for env in envs:
        for w in windows:
            pools = [p for r in rows if r["env"] == env and r["window"] == w for p in r["pools"]]
            if not pools:
                continue
            n = np.array([p["pooled"] for p in pools])
            f = np.array([p["ess_fraction"] for p in pools])
            cut = sum(p["pooled"] < min(w, p["available"]) for p in pools)
            print(f"| {env} | {w} | {len(pools)} | {np.median(n):.0f} ({n.min()}-{n.max()}) | "
                  f"{np.median(f):.3f}, {np.quantile(f, 0.1):.3f}, {f.min():.3f} | {cut} |")
    print("\n### (b) Power against truth (fresh episodes), every window on the same searches\n")
    print("The truth-evaluated searches of all runs of an env (every K), each re-decided by the inner-product "
          "test pooling K batches of its convergence window (as far as the window reaches; `whatif "
          "--split-window`): P(valid | truly opposite), P(valid | truly not opposite), searches with a valid "
          "candidate among those with a truly opposite one, and the fraction of valid candidates that are truly "
          "opposite.\n")
    print("| env | K (re-decided) | truth searches | batches pooled: median | candidates opposite / not / "
          "undetermined | power | false valid rate | searches found | valid truly opposite |")
    print("|---|---|---|---|---|---|---|---|---|")
    for env in envs:
        searches = [s for r in rows if r["env"] == env for s in r["truth"]]
        if not searches:
            continue
        for w in windows:
            f = power_figures(searches, str(w))
            pooled = np.median([s["pooled"][str(w)] for s in searches])
            print(f"| {env} | {w} | {len(searches)} | {pooled:.0f} | {f['counts']} | {_fmt(f['power'])} | "
                  f"{_fmt(f['false_valid'])} | {f['found']} | {_fmt(f['precision'])} |")
    print("\n### (c) Final J with the paper's stop rule (recorded evaluation, 10000 fresh episodes) and parameters\n")
    for env in envs:
        best = next((r.get("J_best_linear") for r in rows if r["env"] == env and "J_best_linear" in r), None)
        label, bound, need = TARGETS[env]
        head = f"#### {env}" + (f" (exact best linear J = {best:.4f})" if best is not None else "")
        print(head + f"; target at K = 10: {label}; the paper's GAPS: {PAPER_PARAMETERS[env]} parameters\n")
        print("| K | J per seed | gap to best linear per seed | mean J | parameters per seed | splits per seed "
              "| expansion stopped | target |")
        print("|---|---|---|---|---|---|---|---|")
        for w in windows:
            rs = sorted((r for r in rows if r["env"] == env and r["window"] == w), key=lambda r: r["seed"])
            if not rs:
                continue
            js = ", ".join(f"{r['J']:.2f}" for r in rs)
            mean = float(np.mean([r["J"] for r in rs]))
            params = ", ".join(str(r["parameters"]) for r in rs)
            splits = ", ".join(str(r["splits"]) for r in rs)
            stopped = ", ".join({"no valid split": "no split", "max splits": "max", "": "open"}.get(
                r["expansion_stopped"] or "", str(r["expansion_stopped"])) for r in rs)
            if best is not None:
                gaps_ = ", ".join(f"{100 * r['gap_to_best_linear']:.1f}%" for r in rs)
                met = sum(r["gap_to_best_linear"] <= bound for r in rs)
                target = f"{met} of {len(rs)} within {100 * bound:.0f}%"
            else:
                gaps_, target = "", f"mean {mean:.2f} vs {bound}"
            print(f"| {w} | {js} | {gaps_} | {mean:.2f} | {params} | {splits} | {stopped} | {target} |")
        print()
    diagnosed = [r for r in rows if r["env"] == "minigolf" and r["window"] == 10]
    if diagnosed:
        print("### (d) Minigolf's expansion attempts (K = 10): where the paper's stop rule ended them\n")
        print("Every recorded search of the K = 10 runs: the searching region's theta, its true gradient "
              "(E g_l + E g_r by the truth episodes, with a bound on its standard error), the convergence "
              "statistic that triggered the attempt, the batches pooled and the smallest per-batch ESS / N "
              "of the window, the candidates truly opposite / not / undetermined, and the valid candidates "
              "re-decided with K = 1 and with the run's K = 10.\n")
        print("| seed | search | iteration | theta | true gradient (se) | T | pooled | min ESS_b / N "
              "| opposite / not / undet. | valid K=1 / K=10 |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in sorted(diagnosed, key=lambda r: r["seed"]):
            n = r["config"]["batch"]
            for t in r["truth"]:
                opp = np.array(t["opposite"])
                grad = t.get("parent_gradient") or [float("nan")]
                se = t.get("parent_se") or [float("nan")]
                ess = min(t["batch_ess"]) / n if t.get("batch_ess") else float("nan")
                print(f"| {r['seed']} | {t['search']} | {t['iteration']} | {t['theta'][0]:.3f} | "
                      f"{grad[0]:.2f} ({se[0]:.2f}) | {t['convergence_statistic']:.2f} | {t['pooled']['10']} | "
                      f"{ess:.2f} | {int((opp == 'yes').sum())} / {int((opp == 'no').sum())} / "
                      f"{int((opp == 'undetermined').sum())} | {sum(t['decisions']['1'])} / {sum(t['decisions']['10'])} |")
        print()
    print("### Cost per run\n\nSeconds, median over seeds: training, calibration, truth.\n")
    print("| env | K | train | calibrate | truth |")
    print("|---|---|---|---|---|")
    for env in envs:
        for w in windows:
            rs = [r for r in rows if r["env"] == env and r["window"] == w]
            if rs:
                print(f"| {env} | {w} | {np.median([r['train_seconds'] for r in rs]):.1f} | "
                      f"{np.median([r['calibrate_seconds'] for r in rs]):.1f} | "
                      f"{np.median([r['truth_seconds'] for r in rs]):.1f} |")
    total = sum(r["train_seconds"] + r["calibrate_seconds"] + r["truth_seconds"] for r in rows)
    print(f"\nCompute: {len(rows)} runs, {total / 60:.0f} min in total (training, calibration, truth).")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", default="/tmp/pooled-split-test-study")
    r.add_argument("--envs", default=",".join(ENVS))
    r.add_argument("--seeds", default="0-4")
    r.add_argument("--windows", default=",".join(str(w) for w in WINDOWS))
    p = sub.add_parser("report")
    p.add_argument("--out", default="/tmp/pooled-split-test-study")
    args = parser.parse_args(argv)
    return cmd_run(args) if args.command == "run" else cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
