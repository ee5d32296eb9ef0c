"""`gaps replay ...`: the handlers behind the subcommands (argument parsing lives in replay.cli)."""

from __future__ import annotations

import errno
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

from recorders.mcap_reader import MAGIC, RecordingError, check_integrity
from recorders.output import OutputFile, held_by_a_writer
from recorders.platform_info import as_json as platform_json
from recorders.platform_info import compare as compare_platforms
from recorders.platform_info import describe as describe_platform
from recorders.platform_info import shown as shown_platform_value
from recorders.platform_info import summary as platform_summary
from recorders.rerun_view import to_rerun

from .calibrate import calibrate, plot_calibration
from .diff import diff
from .evaluation import evaluate
from .recheck import recheck
from .rounding import ULP_BOUND
from .run import MissingPackage, open_run, require
from .truth import truth
from .whatif import plot_whatif, whatif


MAX_CANDIDATES = 1_000_000


def _finite_or_none(x: float):
    return x if math.isfinite(x) else None


def policy_json(run, iteration: int) -> dict:
    """The documented JSON of a policy; infinite region bounds are null (unbounded)."""
    policy = run.policy_at(iteration=iteration)
    if run.started.policy_kind == "linear":
        return {"iteration": iteration, "sigma": run.config.sigma, "K": policy.K.tolist()}
    low, high = policy.partition.boxes()
    sigma = run.config.sigma if run.started.base_family == "gaussian" else None
    return {
        "iteration": iteration,
        "sigma": sigma,
        "regions": [
            {"low": [_finite_or_none(float(v)) for v in lo], "high": [_finite_or_none(float(v)) for v in hi],
             "theta": [float(v) for v in th]}
            for lo, hi, th in zip(low, high, policy.theta)
        ],
    }


def _batch_J_or_none(run) -> float | None:
    """The batch J (last 10), or None when a chunk it is read from is damaged (info names the damage)."""
    try:
        return _finite_or_none(run.batch_J(10))
    except RecordingError:
        return None


def info_dict(run) -> dict:
    c = run.config
    ev = run.evaluation
    return {
        "path": str(run.path), "env": c.env, "algo": c.algo, "seed": c.seed, "iterations": run.n_iterations,
        "iterations_configured": c.iterations, "epochs": len(run.epochs), "expansions_at": run.expansions,
        "batch_J_last10": _batch_J_or_none(run),
        "evaluation": None if ev is None else {"mean": ev.J, "ci_low": ev.ci95_low, "ci_high": ev.ci95_high,
                                              "episodes": ev.episodes, "stderr": ev.J_stderr,
                                              "after_iterations": ev.iterations},
        "parameters": int(run.params_at(run.n_iterations).size) if run.n_iterations else int(run.started.initial_params.size),
        "searches": len(run.searches),
        "complete": run.complete, "cut_short": not run.complete, "problem": run.problem,
        "being_written": held_by_a_writer(run.path),
        "finished": run.finished.reason if run.finished else None,
        "format_version": int(run.metadata.get("gaps.run", {}).get("format_version", 0)),
        "git_commit": run.metadata.get("gaps.run", {}).get("git_commit", ""),
        "platform": platform_json(run.platform),
        "platforms": [{"from_iteration": start, "numerics": p.get("numerics"), "summary": platform_summary(p) if p else None}
                      for start, p in run.platforms] if len(run.platforms) > 1 else None,
    }


def _no_nan(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_no_nan(v) for v in obj]
    return obj


def _print_json(obj) -> None:
    print(json.dumps(_no_nan(obj), indent=2, allow_nan=False))  # NaN/inf become null


def format_J(x: float | None, like: float | None = None) -> str:
    """A return to 4 significant digits, in fixed point (-29.07, 331.5, 12346); `like`: with the
    decimals of that value (a CI's bounds as its mean)."""
    if x is None or not math.isfinite(x):
        return "n/a"
    ref = abs(like if like is not None and math.isfinite(like) else x)
    if ref < 1e-3:
        return f"{x:.4g}"
    return f"{x:.{max(0, 3 - math.floor(math.log10(ref)))}f}"


def cmd_info(args) -> int:
    try:
        with open_run(args.run) as run:
            d = info_dict(run)
    except RecordingError as e:  # (e.g. a chunk info needs is damaged: named as the whole file's first damage)
        damage = check_integrity(args.run)
        raise RecordingError(f"{args.run}: damaged: {damage}") if damage else e
    d["damage"] = check_integrity(args.run) if d["complete"] else ""  # (a cut file was read whole: checked)
    if args.json:
        _print_json(d)
        return 1 if d["damage"] else 0
    print(f"{d['path']}: {d['algo']} on {d['env']}, seed {d['seed']}")
    print(f"  iterations: {d['iterations']} of {d['iterations_configured']}   epochs: {d['epochs']}   "
          f"expansions at iterations: {d['expansions_at']}")
    ev = d["evaluation"]
    evaluated = (f"evaluated J ({ev['episodes']} episodes, 95% CI): {format_J(ev['mean'])} "
                 f"[{format_J(ev['ci_low'], ev['mean'])}, {format_J(ev['ci_high'], ev['mean'])}]" if ev is not None
                 else f"evaluated J: not recorded (gaps replay evaluate {d['path']} computes it)")
    print(f"  batch J (last {min(10, d['iterations'])}): {format_J(d['batch_J_last10'])}   {evaluated}")
    print(f"  parameters: {d['parameters']}   split searches: {d['searches']} "
          f"(list them: gaps replay searches {d['path']})")
    state = f"DAMAGED: {d['damage']}" if d["damage"] else ("complete" if d["complete"] else (
        f"being written (iteration {d['iterations']} so far)" if d["being_written"] else f"CUT SHORT: {d['problem']}"))
    print(f"  file: {state}; run finished: {d['finished'] or 'no (no /run/finished)'}; format {d['format_version']}")
    if run.platform:
        print(f"  platform: {platform_summary(run.platform)}")
        print(f"  numerics: {shown_platform_value(run.platform.get('numerics', '?'))}")
        here = compare_platforms(run.platform, describe_platform(), "it")
        if here.same_numerics is False:
            print(f"  here: {here.sentence}")
    else:
        print("  platform: not named (a record made before records named their platform)")
    for start, p in (run.platforms if len(run.platforms) > 1 else []):
        print(f"  from iteration {start}: {platform_summary(p) if p else 'platform not named'}")
    return 1 if d["damage"] else 0


def _resolve(run, args) -> int:
    return run.resolve(iteration=args.iteration, epoch=args.epoch)


def cmd_policy(args) -> int:
    with open_run(args.run) as run:
        d = policy_json(run, _resolve(run, args))
    if args.json:
        _print_json(d)
        return 0
    print(f"policy at iteration {d['iteration']}, sigma {d['sigma']}")
    if "K" in d:
        print(f"  K = {np.array(d['K'])}")
    for m, r in enumerate(d["regions"] if "regions" in d else []):
        box = ", ".join(f"({'-inf' if lo is None else f'{lo:.4g}'}, {'inf' if hi is None else f'{hi:.4g}'}]"
                        for lo, hi in zip(r["low"], r["high"]))
        print(f"  region {m:3d}: {box}   theta {np.round(r['theta'], 5).tolist()}")
    return 0


def cmd_recheck(args) -> int:
    damage = check_integrity(args.run)
    if damage:  # (what is damaged cannot be re-checked as recorded)
        raise RecordingError(f"{args.run}: damaged: {damage}")
    with open_run(args.run) as run:
        report = recheck(run)
    exact = getattr(args, "exact", False)
    ok = report.exact if exact else report.ok
    if args.json:
        _print_json({**report.as_dict(), "ok": ok, "mode": "exact" if exact else "ulps"})
        return 0 if ok else 1
    rounding = report.rounding
    if report.exact:
        verdict = "every recorded decision and value reproduces exactly"
    elif report.ok:
        verdict = "every recorded decision reproduces exactly; values equal up to rounding"
    else:
        n = rounding.n_decisions
        verdict = f"{_count(n, 'decision')} differ{'s' if n == 1 else ''}" if n else "values differ beyond rounding"
    if report.unverifiable and (report.ok or report.exact):
        verdict += (f"; {_count(len(report.unverifiable), 'attempt')} recorded without samples could not be "
                    "re-derived")
    print(f"{report.path}: {_count(report.iterations, 'iteration')}, {_count(report.attempts, 'expansion attempt')}, "
          f"{_count(report.searches, 'split search', 'split searches')}, {_count(report.expansions, 'expansion')}: "
          f"{verdict}")
    print(f"  {rounding.sentence(report.ulp_bound)}")
    if exact and not report.exact:
        print("  --exact: not bit for bit")
    print(f"  platform: {report.platform}")
    print(f"  Lemma 3.1 (left + right = parent) max relative error: {report.lemma_max_relative_error:.2e}")
    print(f"  convention: {report.convention}")
    if report.rederived < report.iterations:
        print(f"  gradients re-derived from stored samples at {report.rederived} of {report.iterations} iterations "
              "(the record keeps the batch only where a split search ran, or nowhere: --record-batches)")
    if report.note:
        print(f"  note: {report.note}")
    shown = rounding.decisions + ([d for d in rounding.values if d.ulps > report.ulp_bound] if not exact
                                  else rounding.values)
    if shown:
        print("  differences (recorded vs recomputed):")
    for d in shown[:50]:
        print(f"    {d.kind}: {d.line()}")
    if len(shown) > 50:
        print(f"  ... and {len(shown) - 50} more (use --json)")
    return 0 if ok else 1


def _count(n: int, singular: str, plural: str | None = None) -> str:
    return f"{n} {singular if n == 1 else (plural or singular + 's')}"


def searches_list(run) -> list[dict]:
    """One entry per recorded split search, in record order (the N of `whatif --search N`)."""
    out = []
    for n, s in enumerate(run.searches):
        r = s.result
        tested = r.test.n_angles >= s.settings.min_angles
        p = r.test.rayleigh_p[tested]
        out.append({
            "search": n, "iteration": s.iteration, "epoch": s.epoch, "attempt": s.attempt, "region": r.region,
            "axis": r.axis, "candidates": len(r.thresholds), "tested": int(tested.sum()), "valid": int(r.test.valid.sum()),
            "chosen_threshold": r.threshold if r.found else None,
            "p_chosen": float(r.test.rayleigh_p[r.chosen]) if r.found else None,
            "p_min": float(np.nanmin(p)) if np.isfinite(p).any() else None,
            "pooled_iterations": None if r.pool is None else r.pool.iterations.tolist(),
            "pool_ess": None if r.pool is None else r.pool.ess,
        })
    return out


def cmd_searches(args) -> int:
    with open_run(args.run) as run:
        rows = searches_list(run)
    if args.json:
        _print_json(rows)
        return 0
    pooled = any(r["pooled_iterations"] is not None for r in rows)
    print(f"{'search':>6s} {'iteration':>9s} {'epoch':>5s} {'region':>6s} {'axis':>4s} {'candidates':>10s} "
          f"{'tested':>6s} {'valid':>5s} {'chosen threshold':>16s} {'p (chosen)':>10s} {'p (min)':>9s}"
          + (f" {'pooled':>7s} {'ESS':>8s}" if pooled else ""))
    for r in rows:
        chosen = "-" if r["chosen_threshold"] is None else f"{r['chosen_threshold']:.6g}"
        p = "-" if r["p_chosen"] is None else f"{r['p_chosen']:.3g}"
        p_min = "-" if r["p_min"] is None else f"{r['p_min']:.3g}"
        pool = "" if not pooled else (f" {len(r['pooled_iterations']):7d} {r['pool_ess']:8.1f}"
                                      if r["pooled_iterations"] is not None else f" {'-':>7s} {'-':>8s}")
        print(f"{r['search']:6d} {r['iteration']:9d} {r['epoch']:5d} {r['region']:6d} {r['axis']:4d} {r['candidates']:10d} "
              f"{r['tested']:6d} {r['valid']:5d} {chosen:>16s} {p:>10s} {p_min:>9s}{pool}")
    if not rows:
        print("no split searches recorded")
    return 0


def _iterations_text(iterations: list[int]) -> str:
    if not iterations:
        return "its own batch only"
    return f"iterations {iterations[0]}..{iterations[-1]}" if len(iterations) > 1 else f"iteration {iterations[0]}"


def cmd_whatif(args) -> int:
    for name, value in (("candidates", args.candidates), ("grid", args.grid)):
        if value is not None and not 1 <= value <= MAX_CANDIDATES:
            raise ValueError(f"--{name} must be in 1..{MAX_CANDIDATES}; got {value}")
    with open_run(args.run) as run:
        w = whatif(run, args.search, alpha=args.alpha, split_test=args.split_test, correction=args.split_correction,
                   candidates=args.candidates, all_states=args.all_states,
                   grid=args.grid, axis=args.axis, region=args.region, seed=args.seed, window=args.split_window)
    if args.plot:
        plot_whatif(w, args.plot)
    d = w.as_dict()
    if args.json:
        _print_json(d)
        return 0
    print(f"search {d['search']} (iteration {d['iteration']}, region {d['region']}, axis {d['axis']}), "
          f"alpha {d['alpha']}, {d['candidate_set']}")
    print(f"  test: {d['recorded_split_test']} / correction {d['recorded_correction']} recorded, "
          f"{d['split_test']} / {d['correction']} in the what-if")
    if d["recorded_pooled_iterations"] or d["pooled_iterations"]:
        print(f"  pooled batches: {_iterations_text(d['recorded_pooled_iterations'])} recorded, "
              f"{_iterations_text(d['pooled_iterations'])} in the what-if (window {d['split_window']}"
              + (f", ESS {d['pool_ess']:.1f}" if d["pool_ess"] is not None else "") + ")")
    if d["window_note"]:
        print(f"  note: {d['window_note']}")
    print(f"  {'':10s} {'candidates':>10s} {'valid':>6s} {'split at':>12s} {'||g_l||+||g_r||':>16s}")
    for name in ("recorded", "what_if"):
        s = d[name]
        at = "none" if s["chosen_threshold"] is None else f"{s['chosen_threshold']:.6g}"
        stat = "" if s["selection_statistic"] is None else f"{s['selection_statistic']:.6g}"
        print(f"  {name:10s} {s['candidates']:10d} {s['valid']:6d} {at:>12s} {stat:>16s}")
    if d["same_candidates"]:
        print(f"  candidates whose validity flips: {d['flipped_candidates'] or 'none'}")
    print(f"  {decision_sentence(d)}")
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0


def decision_sentence(d: dict) -> str:
    """What the what-if would decide, against the recorded decision, in words."""
    recorded, what_if = d["recorded"]["chosen_threshold"], d["what_if"]["chosen_threshold"]
    if recorded is not None and what_if is None:
        return "decision flips: yes: no split would be made"
    if recorded is None and what_if is not None:
        return f"decision flips: yes: a split would be made at {what_if:.6g}"
    if recorded is None:
        return "decision flips: no: no split either way"
    if d["threshold_moves"]:
        return f"decision flips: no (a split either way); threshold moves: {recorded:.6g} -> {what_if:.6g}"
    return f"decision flips: no; threshold moves: no (the same split, at {recorded:.6g})"


def cmd_calibrate(args) -> int:
    with open_run(args.run) as run:
        c = calibrate(run, args.null, args.draws, args.seed, split_test=args.split_test,
                      correction=args.split_correction, alpha=args.alpha)
    if args.plot:
        plot_calibration(c, args.plot)
    if args.json:
        _print_json(c.as_dict())
        return 0
    d = c.summary()
    print(f"{d['path']}: {d['split_test']}/{d['correction']} at alpha {d['alpha']}, {d['null']} null "
          f"({d['draws']} draws, seed {d['seed']})")
    print(f"  searches: {d['searches']}; with a valid candidate: {d['searches_with_valid']} observed, "
          f"{d['null_expected']:.2f} expected under the null (sd {d['null_sd']:.2f}), z = {d['z']:+.2f}")
    print(f"  valid per tested candidate: {d['valid_rate']:.4f} observed, {d['null_valid_rate']:.4f} under the null "
          f"({d['candidates_tested']} candidates tested)")
    if d["applied_splits"]:
        per = ", ".join(f"{p:.2f}" for p in d["applied_null_p"][:20])
        print(f"  splits applied: {d['applied_splits']}; a null draw of the same search splits too in "
              f"{100 * d['applied_null_split_rate']:.0f}% of draws (per split, null P(#valid >= observed): {per})")
    print(f"  {'search':>6s} {'iter':>6s} {'region':>6s} {'axis':>4s} {'tested':>6s} {'valid':>5s} {'null mean':>9s} "
          f"{'null P(found)':>13s} {'null p':>7s}")
    for x in c.searches[:40]:
        mark = "  split" if x.applied else ""
        print(f"  {x.index:6d} {x.iteration:6d} {x.region:6d} {x.axis:4d} {x.tested:6d} {x.observed_valid:5d} "
              f"{np.mean(x.null_valid):9.2f} {x.null_found_rate:13.2f} {x.null_p:7.2f}{mark}")
    if len(c.searches) > 40:
        print(f"  ... and {len(c.searches) - 40} more (use --json)")
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0


def cmd_truth(args) -> int:
    with open_run(args.run) as run:
        report = truth(run, None if args.all else [args.search], args.episodes, args.seed)
    if args.json:
        _print_json(report.as_dict())
        return 0
    d = report.summary()
    for s in report.searches:
        counts = {o: sum(c.opposite == o for c in s.candidates) for o in ("yes", "no", "undetermined")}
        valid = sum(c.recorded_valid for c in s.candidates)
        chosen = "none chosen" if s.chosen < 0 else (
            f"chosen candidate's true improvement ranks {s.chosen_rank} of {len(s.candidates)}"
            + (" (within its CI of the best)" if s.chosen_indistinguishable_from_best else ""))
        print(f"search {s.index} (iteration {s.iteration}, region {s.region}, axis {s.axis}): {len(s.candidates)} "
              f"candidates, truly opposite {counts['yes']} / not {counts['no']} / undetermined {counts['undetermined']}; "
              f"recorded valid {valid}; {chosen}")
        print(f"  {s.episodes} episodes, seed {s.seed}, spawn key {s.seed_spawn_key}; improvement with {s.step}")
    t = d["confusion"]
    print(f"{d['path']}: {_count(d['searches'], 'search', 'searches')}, {_count(d['candidates'], 'candidate')}")
    print(f"  {'':10s} {'opposite':>9s} {'not':>6s} {'undetermined':>13s}")
    for v in ("valid", "invalid"):
        print(f"  {v:10s} {t[v]['yes']:9d} {t[v]['no']:6d} {t[v]['undetermined']:13d}")
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"  power P(valid | truly opposite) {fmt(d['power'])}; P(valid | not opposite) {fmt(d['false_valid_rate'])}")
    if d["chosen"]:
        print(f"  chosen candidates: {d['chosen']}; truly opposite {d['chosen_truly_opposite']}; best true improvement "
              f"{d['chosen_best']}; within CI of the best {d['chosen_indistinguishable_from_best']}")
    return 0


def cmd_evaluate(args) -> int:
    with open_run(args.run) as run:
        ev = evaluate(run, args.episodes, args.seed, iteration=args.iteration, epoch=args.epoch)
    if args.json:
        _print_json(ev.as_dict())
        return 0
    print(f"iteration {ev.iteration}: J = {ev.J:.6g}  95% CI [{ev.ci95_low:.6g}, {ev.ci95_high:.6g}]  "
          f"({ev.episodes} episodes, seed {ev.seed}, spawn key {ev.seed_spawn_key})")
    if ev.matches_record is not None:
        print("  equals the recorded /run/evaluation exactly" if ev.matches_record
              else "  DIFFERS from the recorded /run/evaluation")
    return 0 if ev.matches_record is not False else 1


def refuse_a_record(target: Path, what: str) -> None:
    """A table or a view is never written over a record, not even with --force: a mistyped output
    name (RUN.mcap for RUN.csv) must not cost the run."""
    if not target.is_file():  # (missing, a folder, a FIFO that open() would wait on: the writer says why)
        return
    try:
        with open(target, "rb") as f:
            is_record = f.read(len(MAGIC)) == MAGIC
    except OSError:
        return
    if is_record:
        raise FileExistsError(f"{target} is a record (MCAP); refusing to replace it with {what} "
                              "(choose another file name)")


def cmd_export(args) -> int:
    require("pandas", "gaps replay export")  # (one line now, before anything is read or written)
    flag, name = ("--csv", args.csv) if args.csv is not None else ("--parquet", args.parquet)
    if not name:  # (an empty shell variable: "" is no file name)
        print(f"gaps replay: error: {flag} '': give the file to write, e.g. {flag} {Path(args.run).stem}."
              f"{flag[2:]}", file=sys.stderr)
        return 2
    if flag == "--parquet":
        require("pyarrow", "--parquet", "; or write CSV: --csv FILE")
    target = Path(name)
    refuse_a_record(target, "a table")
    output = OutputFile.create(target, force=args.force)  # (refuses a folder, an existing file without --force)
    try:
        with open_run(args.run) as run:
            table = run.scalars()
        data = io.BytesIO()
        if flag == "--csv":
            data.write(table.to_csv(index=False).encode())
        else:
            table.to_parquet(data, index=False)
        try:  # written beside the target and renamed into place: a full disk leaves nothing behind
            output.write(data.getbuffer())
            output.publish()
        except OSError as e:
            raise OSError(e.errno, f"{e.strerror or e}; nothing was written", str(target)) from None
    finally:
        output.close()
    if not args.json:
        print(f"wrote {target}: {len(table)} iterations x {len(table.columns)} columns")
    else:
        _print_json({"path": str(target), "rows": len(table), "columns": list(table.columns)})
    return 0


def cmd_diff(args) -> int:
    tolerance = getattr(args, "tolerance", None)
    if tolerance is not None and not (math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"--tolerance must be a finite number of ulps, 0 or more (the documented bound: "
                         f"{ULP_BOUND:.0f}); got {tolerance}")
    result = diff(args.a, args.b)
    ok = result.identical if tolerance is None else result.within(tolerance)
    if args.json:
        _print_json({**result.as_dict(), "ok": ok, "tolerance_ulps": tolerance})
        return 0 if ok else 1
    where = ("the run's start" if result.iteration is not None and result.iteration < 0
             else f"iteration {result.iteration}")
    if result.identical:
        print("identical (every message but the wall clock)")
    elif not result.config_differences and not result.rounding.decisions:
        bound = ULP_BOUND if tolerance is None else tolerance
        verdict = "equal up to rounding" if result.rounding.within(bound) else "different beyond rounding"
        print(f"{verdict}: {result.rounding.sentence(bound)}")
        print(f"  first at {where}, topic {result.topic}: {result.detail}")
        if tolerance is None and result.equal_up_to_rounding:
            print(f"  (not bit for bit: exit 1; --tolerance {ULP_BOUND:.0f} accepts values within that many ulps)")
    else:
        print(f"different: first at {where}, topic {result.topic}: {result.detail}")
        if result.rounding.decisions or result.rounding.values:
            print(f"  {result.rounding.sentence(ULP_BOUND if tolerance is None else tolerance)}")
        for key, (x, y) in (result.config_differences or {}).items():
            print(f"  setting {key}: {x!r} vs {y!r}")
    for key, (x, y) in (result.neutral_differences or {}).items():
        print(f"  setting {key}: {x!r} vs {y!r} (cannot change results: not a difference)")
    if result.platform:
        print(f"  platform: {result.platform}")
    return 0 if ok else 1


def cmd_to_rerun(args) -> int:
    color_by = args.color_by
    if color_by != "norm":
        if not color_by.isdigit():
            raise ValueError(f"--color-by must be 'norm' or an action component index; got {color_by!r}")
        color_by = int(color_by)
    if args.out is not None:
        refuse_a_record(Path(args.out), "a Rerun view")
    out = to_rerun(args.run, out=args.out, force=args.force, color_by=color_by)
    print(f"wrote {out}")
    return 0


COMMANDS = {
    "to-rerun": cmd_to_rerun, "searches": cmd_searches,
    "info": cmd_info, "policy": cmd_policy, "recheck": cmd_recheck, "whatif": cmd_whatif,
    "evaluate": cmd_evaluate, "diff": cmd_diff, "export": cmd_export, "calibrate": cmd_calibrate,
    "truth": cmd_truth,
}


WRITE_FAILED = 74  # EX_IOERR of sysexits.h: an output could not be written (full disk, I/O error)
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.ETIMEDOUT}


def run_command(args) -> int:
    """Run a replay subcommand; readable one-line errors with exit code 2 (74: an output could not be written)."""
    try:
        return COMMANDS[args.replay_command](args)
    except BrokenPipeError:
        raise  # the reader of our output went away: replay.cli exits quietly
    except (RecordingError, FileExistsError, MissingPackage) as e:
        print(f"gaps replay: error: {e}", file=sys.stderr)
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"gaps replay: error: {where}{e.strerror or e}", file=sys.stderr)
        if e.errno in WRITE_ERRNOS:
            return WRITE_FAILED
    except (IndexError, ValueError) as e:
        print(f"gaps replay: error: {e}", file=sys.stderr)
    return 2
