"""A report of many runs computed only from their records: no training, no simulation.

`report(inputs)` reads the records that `inputs` names -- files and folders in any mix, a folder
standing for every `*.mcap` under it (but hidden ones) -- and writes `report.md`, `report.csv`,
`report.json` and `figures/*.png` into `out`: by default the folder when `inputs` is one folder,
else a new folder beside the first input (`default_out`). Per (env, algo): the number of seeds; the evaluated J as
the mean over seeds of each run's **recorded evaluation** (`/run/evaluation`: the final policy on
fresh episodes) with a 95% t-interval over seeds; the same for the batch-mean J of the last 10
iterations; parameters, splits, iterations and wall time per run; on LQR the exact J of the best
linear policy; with `paper=True`, the paper's Table 1 value and d beside each row. A record that
cannot be read is named in the report and left out; the others are reported. Runs of one
(env, algo) made with other settings (anything but the seed, threads and eval_episodes) are rows
of their own, named by the settings that differ; a second record of the same run (settings and
seed, e.g. a copy in a backup folder) is named and left out.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import platform
import typing
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from gaps.config import Config, ConfigError, unused_settings
from gaps.envs import make_env
from gaps.lqr_exact import NotComputable, best_linear_policy
from recorders.mcap_reader import RecordingError
from recorders.output import OutputFile

from .many import (NOT_SETTINGS, NoRecords, as_inputs, display_name, display_root, find_records, settings_labels,
                   shown_value)
from .run import open_run

LAST = 10  # the batch-mean J of the last LAST iterations

# The paper's Table 1 (mean return and 95% CI over its runs; d = number of policy parameters),
# from ../shared/paper/gaps-paper.txt, section 6 (as gathered in ../shared/REFERENCE.md).
PAPER_SOURCE = "the GAPS paper, Table 1 (section 6)"
PAPER_TABLE1 = {
    ("lqr1d", "gpomdp"): (1, -16.8, (-16.97, -16.74)),
    ("lqr2d", "gpomdp"): (4, -35.1, (-35.35, -34.68)),
    ("minigolf", "gpomdp"): (1, -73.16, (-74.73, -71.59)),
    ("swimmer", "gpomdp"): (16, 24.2, (23.59, 24.80)),
    ("halfcheetah", "gpomdp"): (102, 176.58, (153.06, 200.09)),
    ("ant", "gpomdp"): (216, 331.5, (315.42, 347.57)),
    ("lqr1d", "gaps"): (10, -15.3, (-15.76, -15.07)),
    ("lqr2d", "gaps"): (14, -41.0, (-44.22, -37.81)),
    ("minigolf", "gaps"): (6, -6.2, (-7.45, -4.98)),
    ("swimmer", "gaps"): (4, 27.26, (26.63, 27.88)),
    ("halfcheetah", "gaps"): (12, 98.46, (97.86, 99.05)),
    ("ant", "gaps"): (16, 134.58, (116.07, 152.68)),
}
# Table 1's variants (`variant` of a row): a row's settings compared with its environment's preset
# (gaps.config.Config.resolved). "preset": none differs; "pooled": the pooled sound split test
# (docs/algorithm.md) with the paper's stop rule; "public-code": the settings the public research
# code ran with (learnRL 38b0c45, ../shared/REFERENCE.md): run.py's defaults sigma = 0.1, alpha
# = 0.1 and max_splits 10, its split search retried after every failure, its scripts' optimizer,
# step, batch and iterations; its GPOMDP (algorithms/policy_gradient.py) builds `Adam()` without
# the script's --lr, so it ran with Adam's default step 1e-3. Any other row is named by its settings.
POOLED = {"split_test": "inner-product", "split_window": 10}
_PUBLIC_GAPS = {"sigma": 0.1, "alpha": 0.1, "max_splits": 10, "expansion_retries": 1000}
_PUBLIC_LQR_GAPS = {**_PUBLIC_GAPS, "max_splits": 5, "iterations": 500}
_PUBLIC_GPOMDP = {"sigma": 0.1, "step_size": 0.001}
PUBLIC_CODE = {
    ("lqr1d", "gaps"): _PUBLIC_LQR_GAPS, ("lqr2d", "gaps"): _PUBLIC_LQR_GAPS, ("minigolf", "gaps"): _PUBLIC_GAPS,
    ("swimmer", "gaps"): _PUBLIC_GAPS,
    ("halfcheetah", "gaps"): {**_PUBLIC_GAPS, "batch": 200},  # Adam 1, as the preset
    ("ant", "gaps"): {**_PUBLIC_GAPS, "batch": 200, "optimizer": "adam", "step_size": 0.1},
    ("lqr1d", "gpomdp"): {**_PUBLIC_GPOMDP, "iterations": 500}, ("lqr2d", "gpomdp"): {**_PUBLIC_GPOMDP, "iterations": 500},
    **{(env, "gpomdp"): _PUBLIC_GPOMDP for env in ("minigolf", "swimmer", "halfcheetah", "ant")},
}
STATE_RANGES_1D = {"lqr1d": (-5.0, 5.0), "minigolf": (0.0, 20.0)}  # where the start states are drawn
ENV_ORDER = ("lqr1d", "lqr2d", "minigolf", "swimmer", "halfcheetah", "ant")
ALGO_COLORS = {"gaps": "tab:red", "gpomdp": "tab:blue"}
MIN_SEEDS_FOR_BAND = 3  # a t-interval over 2 seeds (1 degree of freedom) reaches 9 sd either side: their curves instead
LEGEND_ENTRIES = 12  # at most this many entries in a figure's legend; the rest are counted in one more
SEEDS_DRAWN_APART = 10  # up to this many seeds: one coloured line (or panel) each; more: drawn together
PANELS = 20  # at most this many 2-D partitions, one panel each (the lowest seeds)
LABELLED_COLUMNS = 24  # up to this many rows of one env in the final-J figure: a labelled column each; more: numbered
FIGURE_WIDTH = 20.0  # inches: the final-J figure's panels wrap into lines of at most this width (one env never splits)
CSV_COLUMNS = (
    "env", "algo", "settings", "seeds", "J_mean", "J_ci_low", "J_ci_high", "params_mean", "splits_mean",
    "J_last10_mean", "J_last10_ci_low", "J_last10_ci_high", "params_min", "params_max", "splits_min", "splits_max",
    "iterations_mean", "wall_time_mean_s", "eval_episodes", "J_star_exact", "paper_J", "paper_J_ci_low",
    "paper_J_ci_high", "paper_d", "cut_runs", "J_seeds",
)
TABLE1_COLUMNS = ("env", "algo", "variant", "seeds", "J_mean", "J_ci_low", "J_ci_high", "params_mean", "splits_mean",
                  "paper_J", "paper_d", "J_seeds")  # table1.csv, written with paper=True


class ReportError(ValueError):
    """Nothing to report; the message is one line for the user."""


@dataclass
class RunRecord:
    """The numbers of one record that the report uses."""

    path: str
    env: str
    algo: str
    seed: int
    iterations: int
    iterations_configured: int
    complete: bool
    finished: str | None
    final_J: float | None  # recorded evaluation
    final_J_stderr: float | None
    eval_episodes: int | None
    J_last10: float
    params: int
    splits: int
    split_iterations: list[int]
    wall_time_s: float
    config: dict
    curve: list[float] = field(repr=False)  # batch-mean J per iteration
    policy: dict = field(repr=False)  # the final policy: {"low", "high", "theta"} (piecewise) or {"K"}
    git_commit: str = ""
    git_dirty: str = ""  # "true": made from a checkout with uncommitted changes (its code is not git_commit's)
    versions: dict = field(default_factory=dict)
    platform: str = ""  # the record's own platform (its `numerics` line); "" for a record that names none

    def for_json(self) -> dict:
        d = asdict(self)
        d.pop("policy")
        return d


def read_run(path: Path) -> RunRecord:
    with open_run(path) as run:
        c = run.config
        series = run.series()
        n = run.n_iterations
        policy = run.policy_at(iteration=n)
        if run.started.policy_kind == "linear":
            shape = {"K": policy.K.tolist()}
        else:
            low, high = policy.partition.boxes()
            shape = {"low": low.tolist(), "high": high.tolist(), "theta": policy.theta.tolist()}
        ev = run.evaluation
        meta = run.metadata.get("gaps.run", {})
        return RunRecord(
            path=str(path), env=c.env, algo=c.algo, seed=c.seed, iterations=n, iterations_configured=c.iterations,
            complete=run.complete, finished=run.finished.reason if run.finished else None,
            final_J=ev.J if ev is not None else None, final_J_stderr=ev.J_stderr if ev is not None else None,
            eval_episodes=ev.episodes if ev is not None else None,
            J_last10=float(series["J"][-LAST:].mean()) if n else float("nan"),
            params=int(policy.n_params), splits=len(run.splits), split_iterations=run.expansions,
            wall_time_s=run.wall_time(), config=asdict(c), curve=series["J"].tolist(), policy=shape,
            git_commit=meta.get("git_commit", ""), git_dirty=meta.get("git_dirty", ""), versions=run.metadata.get("gaps.versions", {}),
            platform=(run.platform or {}).get("numerics", ""),
        )


def t_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval over seeds (NaN bounds for fewer than 2 values)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if len(x) < 2:
        return mean, math.nan, math.nan
    from scipy.stats import t  # noqa: PLC0415 - the report alone needs it; training never imports scipy.stats

    half = float(t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))
    return mean, mean - half, mean + half


def exact_best_linear(env: str, config: dict) -> float | None:
    if not env.startswith("lqr"):
        return None
    try:
        _, best = best_linear_policy(make_env(env), config["sigma"], config["horizon"], config["gamma"])
    except NotComputable:  # (shown as "—": not computable in float64)
        return None
    return float(best)


@dataclass
class Report:
    folder: Path  # where the report is written
    runs: list[RunRecord]
    rows: list[dict]
    unreadable: list[tuple[str, str]]  # (path, why)
    incomplete: list[str]
    figures: list[str]
    paper: bool
    duplicates: list[tuple[str, str]] = field(default_factory=list)  # (path, the record kept of that run)
    inputs: list[Path] = field(default_factory=list)  # the files and folders asked for
    # a left-out GPOMDP copy whose record has other GAPS-only settings: its path -> "alpha=0.1, not 0.05"
    unused_differences: dict[str, str] = field(default_factory=dict)

    def name(self, path: str) -> str:
        """A record as the report shows it: relative to the folder asked for (or to the one that
        holds every input), so that a record in a subfolder keeps its folder."""
        return display_name(path, display_root(self.inputs or [self.folder]))


def default_out(inputs: list[Path]) -> Path:
    """One folder: that folder. Anything else: a folder beside the first input, named after it
    (`report-a`, `report-a-and-2-more`), so that a comparison of chosen runs never replaces the
    report of the folder they are in."""
    if len(inputs) == 1 and inputs[0].is_dir():
        return inputs[0]
    first = inputs[0]
    stem = first.stem if first.suffix == ".mcap" else first.name
    more = f"-and-{len(inputs) - 1}-more" if len(inputs) > 1 else ""
    return first.parent / f"report-{stem or 'runs'}{more}"


def collect(inputs: list[Path]) -> tuple[list[RunRecord], list[tuple[str, str]]]:
    runs, unreadable = [], []
    for path in find_records(inputs):  # (hidden files under a folder are left out: e.g. a sweep's size probe)
        try:
            runs.append(read_run(path))
        except (RecordingError, ValueError, IndexError, OSError) as e:
            unreadable.append((str(path), str(e).splitlines()[0] if str(e) else type(e).__name__))
    return runs, unreadable


def settings_of(r: RunRecord) -> dict:
    """What decides a run's training but its seed (`threads` does not; `eval_episodes` only how
    precisely its evaluated J is measured, and a row lists those): runs that differ only there are one row."""
    return settings_of_config(r.config)


def variant_of(env: str, algo: str, settings: dict) -> str:
    """The row's Table 1 variant: preset, pooled, public-code, or the settings that differ from the
    preset ("sigma=0.1 step_size=0.001"), unique per settings."""
    try:
        preset = settings_of_config(asdict(Config(env=env, algo=algo).resolved()))
    except ValueError:  # an environment this version does not know: no preset to compare with
        return "unknown"
    differ = {k: settings.get(k) for k in sorted(set(preset) | set(settings)) if settings.get(k) != preset.get(k)}
    if not differ:
        return "preset"
    # (the pooled split test is GAPS's: a GPOMDP run given its flags is named by them, not "pooled")
    for name, named in (("pooled", POOLED if algo == "gaps" else None), ("public-code", PUBLIC_CODE.get((env, algo)))):
        if differ == named:
            return name
    # (each value in full, as given: rounded, sigma=0.31 and sigma=0.3100001 would be one name for two rows)
    return " ".join(f"{k}={v}" for k, v in differ.items())


def settings_of_config(config: dict) -> dict:
    """(A float setting given as an int, Config(sigma=1) in a script, is the float: the same run as sigma=1.0.
    A GPOMDP run's GAPS-only settings, `sweep --algo gaps,gpomdp --alpha 0.1`, change nothing it computes:
    they are not its settings, and its row is the one without them.)"""
    ignored = {*NOT_SETTINGS, *unused_settings(config.get("algo"))}
    return {k: float(v) if k in _FLOAT_SETTINGS and type(v) is int else v
            for k, v in config.items() if k not in ignored}


_FLOAT_SETTINGS = {name for name, hint in typing.get_type_hints(Config).items()
                   if hint is float or float in typing.get_args(hint)}


def distinct(runs: list[RunRecord]) -> tuple[list[RunRecord], list[tuple[str, str]]]:
    """One record per run (settings and seed): of copies the one with the most iterations is kept,
    then the one whose evaluation has the most episodes (eval_episodes is not a setting: the same
    training, its J measured more precisely), then the one nearest the top of the folder."""
    kept: dict[str, RunRecord] = {}
    duplicates = []
    for r in sorted(runs, key=lambda r: (-r.iterations, -(r.eval_episodes or 0), len(Path(r.path).parts), r.path)):
        key = json.dumps({**settings_of(r), "seed": r.seed}, sort_keys=True)
        if key in kept:
            duplicates.append((r.path, kept[key].path))
        else:
            kept[key] = r
    ids = {id(r) for r in kept.values()}
    return [r for r in runs if id(r) in ids], sorted(duplicates)


def left_out_copy(r: Report, path: str, kept: str, quote=lambda x: x) -> str:
    """Why a copy was left out, as report.md's Notes and `gaps report`'s stderr say it."""
    unused = r.unused_differences.get(path)
    return (f"{quote(shown(path))}: the same run (settings and seed) as {quote(shown(kept))}"
            + (f" (it differs only in settings GPOMDP does not use: {shown(unused)})" if unused else ""))


def unused_differences(copy: RunRecord, kept: RunRecord) -> str:
    """The settings a copy's record has other than the kept one's that its algorithm does not use
    (see settings_of_config), as `alpha=0.1, not 0.05`; "" when none."""
    return ", ".join(f"{k}={shown_value(copy.config.get(k))}, not {shown_value(kept.config.get(k))}"
                     for k in sorted(set(copy.config) | set(kept.config))
                     if copy.config.get(k) != kept.config.get(k) and k not in settings_of_config(copy.config)
                     and k not in NOT_SETTINGS)


def is_cut(r: RunRecord) -> bool:
    """A run that did not reach its end: cut short, interrupted, or stopped by an error. (A run
    that diverged did end: divergence is a result of its settings.)"""
    ended = r.finished == "diverged" or (r.finished == "iterations" and r.iterations == r.iterations_configured)
    return not (r.complete and ended)


def summarize(runs: list[RunRecord], paper: bool) -> list[dict]:
    """One row per (env, algo, settings). A row's numbers are those of its runs that reached
    their end; cut runs (`is_cut`) are counted in `cut_runs` and left out of them, since a run
    cut at iteration 72 of 200 is not a sample of the same quantity."""
    groups: dict[tuple[str, str, str], list[RunRecord]] = defaultdict(list)
    for r in runs:
        groups[(r.env, r.algo, json.dumps(settings_of(r), sort_keys=True))].append(r)
    keys = list(groups)  # labels: the settings that differ between the rows of one (env, algo)
    labels = dict(zip(keys, settings_labels([json.loads(k) for _, _, k in keys])))
    order = {e: i for i, e in enumerate(ENV_ORDER)}
    rows = []
    variants = {key: variant_of(key[0], key[1], json.loads(key[2])) for key in groups}
    rank = {"preset": 0, "pooled": 1, "public-code": 2}  # then the other variants, by their settings
    for key, every in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][:2],
                                                             rank.get(variants[kv[0]], 3), labels[kv[0]])):
        env, algo, _ = key
        group, cut = [r for r in every if not is_cut(r)], [r for r in every if is_cut(r)]
        J, low, high = t_interval([r.final_J for r in group])
        L, L_low, L_high = t_interval([r.J_last10 for r in group])
        params, splits = [r.params for r in group] or [math.nan], [r.splits for r in group] or [math.nan]
        row = {
            "env": env, "algo": algo, "settings": labels[key], "variant": variants[key],
            "seeds": len(group), "J_mean": J, "J_ci_low": low, "J_ci_high": high,
            # (a run with no finite evaluated J -- none recorded, or it diverged -- is one of the row's
            # seeds but not of its J's)
            "J_seeds": sum(r.final_J is not None and math.isfinite(r.final_J) for r in group),
            "params_mean": float(np.mean(params)), "splits_mean": float(np.mean(splits)),
            "J_last10_mean": L, "J_last10_ci_low": L_low, "J_last10_ci_high": L_high,
            "params_min": min(params), "params_max": max(params), "splits_min": min(splits), "splits_max": max(splits),
            "iterations_mean": float(np.mean([r.iterations for r in group])) if group else math.nan,
            "wall_time_mean_s": float(np.mean([r.wall_time_s for r in group])) if group else math.nan,
            "eval_episodes": sorted({r.eval_episodes for r in group if r.eval_episodes is not None}),
            "J_star_exact": exact_best_linear(env, every[0].config),
            "paper_J": None, "paper_J_ci_low": None, "paper_J_ci_high": None, "paper_d": None,
            "cut_runs": len(cut),
        }
        if paper and (env, algo) in PAPER_TABLE1:
            d, pj, (pl, ph) = PAPER_TABLE1[(env, algo)]
            row.update(paper_J=pj, paper_J_ci_low=pl, paper_J_ci_high=ph, paper_d=d,
                       not_table1_settings=preset_differences(every))
        row["seed_list"] = sorted(r.seed for r in group)
        row["records"] = sorted(r.path for r in group)
        row["cut_records"] = sorted(r.path for r in cut)
        rows.append(row)
    return rows


def preset_differences(runs: list[RunRecord]) -> str:
    """The settings of `runs` (one row) that are not those `gaps reproduce table1` runs with (the
    environment's preset), as `iterations=2 (preset 1000), ...`; "" when they are those."""
    c = runs[0].config
    try:
        preset = asdict(Config(env=c["env"], algo=c["algo"]).resolved())
    except (ConfigError, KeyError, TypeError, ValueError):
        return ""
    ignored = {"seed", "threads", *unused_settings(c["algo"])}
    values = {k: [r.config.get(k) for r in runs] for k in preset if k not in ignored}
    return ", ".join(f"{k}={'/'.join(sorted({shown_value(v) for v in got}))} (preset {shown_value(preset[k])})"
                     for k, got in sorted(values.items()) if any(v != preset[k] for v in got))


def report(inputs, paper: bool = False, command_line: str = "", out: str | os.PathLike | None = None) -> Report:
    """Read the records `inputs` names (a file or folder, or a list of them in any mix) and write
    the report files into `out` (created if missing; default: `default_out`). Raises ReportError
    when there is nothing to report (no readable record) or `out` cannot be a folder."""
    inputs = as_inputs(inputs)
    if not inputs:
        raise ReportError("nothing to report: give record files or folders")
    if out is not None and not str(out):  # (an empty shell variable: not "the current folder")
        raise ReportError("--out '': give the folder for the report, e.g. --out cmp")
    try:
        runs, unreadable = collect(inputs)
    except NoRecords as e:
        raise ReportError(str(e)) from None
    by_path = {r.path: r for r in runs}
    runs, duplicates = distinct(runs)
    if not runs:
        why = f"; unreadable: {unreadable[0][0]}: {unreadable[0][1]}" if unreadable else ""
        where = f"under {inputs[0]}" if len(inputs) == 1 and inputs[0].is_dir() else "in " + ", ".join(map(str, inputs))
        raise ReportError(f"no readable GAPS record (*.mcap) {where}{why}")
    folder = Path(out) if out is not None else default_out(inputs)
    if out is None and folder != inputs[0] and (folder.is_symlink() or folder.exists() and not folder.is_dir()):
        # (a name the report made up: a link there is never followed, a file there never replaced)
        what = f"a symbolic link (to {os.readlink(folder)})" if folder.is_symlink() else "not a folder"
        raise ReportError(f"{folder}, the report's default folder for these records, is {what}; choose where the "
                          "report goes with --out DIR")
    if folder.exists() and not folder.is_dir():
        raise ReportError(f"--out {folder} is not a folder")
    rows = summarize(runs, paper)
    incomplete = [r.path for r in runs if not (r.complete and r.finished == "iterations"
                                                 and r.iterations == r.iterations_configured)]
    figures_folder = _figures_folder(folder)
    images = draw_figures(runs, rows, paper)
    figures = [str(Path("figures") / name) for name in images]
    unused = {p: unused_differences(by_path[p], by_path[k]) for p, k in duplicates}
    result = Report(folder, runs, rows, unreadable, incomplete, figures, paper, duplicates, inputs,
                    {p: d for p, d in unused.items() if d})
    # Everything is made before anything is written; then every file is written beside its
    # place and all are renamed into place together (a link there is replaced, never followed).
    files = {folder / "report.md": markdown(result, command_line).encode(),
             folder / "report.csv": _csv_text(rows).encode(),
             folder / "report.json": _json_text(result, command_line).encode()}
    if paper:
        files[folder / "table1.csv"] = _csv_text(rows, TABLE1_COLUMNS).encode()
    figures_folder.mkdir(parents=True, exist_ok=True)  # (and `folder`, when it is new)
    files.update({figures_folder / name: png for name, png in images.items()})
    write_together(files)
    _remove_stale_figures(figures_folder, set(images))
    stale = folder / "table1.csv"  # (of an earlier --paper report: it would sit beside report.csv as if current)
    if not paper and stale.is_file() and not stale.is_symlink():
        stale.unlink()
    return result


def _figures_folder(folder: Path) -> Path:
    out = folder / "figures"
    if out.is_symlink():
        raise ReportError(f"{out} is a symbolic link (to {os.readlink(out)}); the report writes its figures only "
                          "into a folder of its own there and never through a link: remove the link")
    return out


def write_together(files: dict[Path, bytes]) -> None:
    """Write every file beside its place (.NAME.<random>.tmp), then rename each into place: all
    of them or, if a write fails (a full disk), none -- the earlier files stay as they were."""
    outputs: list[OutputFile] = []
    try:
        for path, data in files.items():
            outputs.append(OutputFile.create(path, force=True))
            try:
                outputs[-1].write(data)
            except OSError as e:
                raise OSError(e.errno, e.strerror, str(path)) from None
        for out in outputs:
            out.publish()
    finally:
        for out in outputs:
            out.close()


def _remove_stale_figures(out: Path, now: set[str]) -> None:
    """A figure of an earlier report whose runs are gone would sit beside the new ones as if
    current: the report's own figures that were not drawn now are removed (nothing else is)."""
    for stale in [*out.glob("learning-*.png"), *out.glob("partitions-*.png"), out / "final-J.png"]:
        if stale.name not in now and stale.is_file() and not stale.is_symlink():
            stale.unlink()


def _clean(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _csv_text(rows: list[dict], columns: tuple[str, ...] = CSV_COLUMNS) -> str:
    f = io.StringIO(newline="")
    writer = csv.writer(f, lineterminator="\n")  # (the csv module's default is CRLF: a committed CSV diffs badly)
    writer.writerow(columns)
    for row in rows:
        values = []
        for name in columns:
            v = row.get(name)
            if isinstance(v, list):
                v = " ".join(str(x) for x in v)
            values.append("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
        writer.writerow(values)
    return f.getvalue()


def _json_text(r: Report, command_line: str) -> str:
    """(Paths are as the file system has them: a name that is not UTF-8 keeps its bytes as
    \\udcXX escapes, which json writes as ASCII and Python's os.fsencode turns back into the name.)"""
    doc = {"command_line": command_line, "paper_source": PAPER_SOURCE if r.paper else None,
           "rows": r.rows, "runs": [x.for_json() for x in r.runs],
           "unreadable": [{"path": p, "why": w} for p, w in r.unreadable],
           "duplicates": [{"path": p, "same_run_as": k} for p, k in r.duplicates], "incomplete": r.incomplete,
           "figures": r.figures}
    return json.dumps(_clean(doc), indent=1, allow_nan=False, ensure_ascii=True)


def shown(text) -> str:
    """A name as a report shows it: bytes that are not UTF-8 and unprintable characters escaped
    (x\\xff.mcap, a\\nb.mcap), so that it can be printed and written as UTF-8."""
    text = os.fsencode(str(text)).decode("utf-8", "backslashreplace")
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _cell(text) -> str:
    """`shown`, safe inside a Markdown table cell (a '|' would end the cell)."""
    return shown(text).replace("|", "\\|")


def _fmt(x, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}g}"


def _interval(low, high) -> str:
    return "—" if low is None or not math.isfinite(low) else f"[{_fmt(low)}, {_fmt(high)}]"


def markdown(r: Report, command_line: str) -> str:
    title = ", ".join(map(str, r.inputs[:4])) + (f" and {len(r.inputs) - 4} more" if len(r.inputs) > 4 else "")
    lines = [f"# Report: {shown(title or r.folder)}", ""]
    if command_line:
        lines += [f"Made by `{shown(command_line)}` from the records alone (no training, no simulation).", ""]
    lines += [
        f"Evaluated J: mean over seeds of each run's recorded evaluation (`/run/evaluation`: the final policy on "
        f"fresh episodes of its own seed stream), with a 95% t-interval over seeds (— with one seed; seeds "
        f"4 (J of 3): over those with an evaluation). Batch J: the mean "
        f"over seeds of the batch-mean return of each run's last {LAST} iterations. d: parameters of the final "
        f"policy (mean, min-max over seeds). Runs cut short (or interrupted) are left out of a row's numbers "
        f"and counted beside its seeds.", "",
    ]
    with_settings = any(row["settings"] for row in r.rows)
    head = "| env | algo |" + (" settings |" if with_settings else "") + \
        " seeds | evaluated J | 95% CI | batch J (last 10) | d | splits | iterations | wall time / run |"
    sep = "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if with_settings else "")
    if r.paper:
        head += " paper J | paper 95% CI | paper d | variant |"
        sep += "---|---|---|---|"
    if any(row["J_star_exact"] is not None for row in r.rows):
        head += " exact best linear J* |"
        sep += "---|"
    lines += [head, sep]
    for row in r.rows:
        d = (f"{_fmt(row['params_mean'], 3)} ({row['params_min']}-{row['params_max']})"
             if row["params_min"] != row["params_max"] else str(row["params_min"])) if row["seeds"] else "—"
        splits = (f"{_fmt(row['splits_mean'], 3)} ({row['splits_min']}-{row['splits_max']})"
                  if row["splits_min"] != row["splits_max"] else str(row["splits_min"])) if row["seeds"] else "—"
        seeds = str(row["seeds"]) + (f" (J of {row['J_seeds']})" if row["J_seeds"] != row["seeds"] else "")
        seeds += f" (+{row['cut_runs']} cut, left out)" if row["cut_runs"] else ""
        line = (f"| {row['env']} | {row['algo']} |" + (f" {_cell(row['settings']) or '—'} |" if with_settings else "") +
                f" {seeds} | {_fmt(row['J_mean'])} | "
                f"{_interval(row['J_ci_low'], row['J_ci_high'])} | {_fmt(row['J_last10_mean'])} | {d} | {splits} | "
                f"{_fmt(row['iterations_mean'], 5)} | {_duration(row['wall_time_mean_s'])} |")
        if r.paper:
            line += (f" {_fmt(row['paper_J'])} | {_interval(row['paper_J_ci_low'], row['paper_J_ci_high'])} | "
                     f"{row['paper_d'] if row['paper_d'] is not None else '—'} | {row['variant']} |")
        if any(x["J_star_exact"] is not None for x in r.rows):
            line += f" {_fmt(row['J_star_exact'])} |"
        lines.append(line)
    if r.paper:
        lines += ["", f"Paper values: {PAPER_SOURCE}."]
    lines += ["", "## Runs", "", "| record | seed | evaluated J ± 95% (episodes) | batch J (last 10) | d | splits at | iterations | wall time |",
              "|---|---|---|---|---|---|---|---|"]
    for x in sorted(r.runs, key=lambda x: (x.env, x.algo, x.seed)):
        ev = f"{_fmt(x.final_J)} ± {_fmt(1.96 * x.final_J_stderr, 2)} ({x.eval_episodes})" if x.final_J is not None else "—"
        at = ", ".join(map(str, x.split_iterations[:12])) + (" …" if len(x.split_iterations) > 12 else "")
        lines.append(f"| {_cell(r.name(x.path))} | {x.seed} | {ev} | {_fmt(x.J_last10)} | {x.params} | {at or '—'} | "
                     f"{x.iterations}/{x.iterations_configured} | {_duration(x.wall_time_s)} |")
    if r.figures:
        lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in r.figures]
    notes = []
    for path, why in r.unreadable:
        notes.append(f"- **Unreadable, left out:** `{shown(path)}`: {shown(why)}")
    for path, kept in r.duplicates:
        notes.append(f"- **Left out:** {left_out_copy(r, path, kept, lambda x: f'`{x}`')}")
    cut = {p for row in r.rows for p in row["cut_records"]}
    for path in r.incomplete:
        what = "left out of its row's numbers, listed under Runs" if path in cut else "reported with what it has"
        notes.append(f"- **Incomplete run** (cut short or not finished; {what}): `{shown(path)}`")
    for row in r.rows:
        if row.get("not_table1_settings"):
            settings = f" ({row['settings']})" if row["settings"] else ""
            notes.append(f"- **Not Table 1's settings**, so its paper columns are beside other runs than the paper's: "
                         f"{row['env']} {row['algo']}{settings}: {shown(row['not_table1_settings'])}")
    for row in r.rows:  # a row pools its seeds: say where they were not made alike
        of_row = _row_runs(row, r.runs)
        name = f"{row['env']} {row['algo']}" + (f" ({row['variant' if r.paper else 'settings']})"
                                                if row["variant" if r.paper else "settings"] else "")
        row_commits = sorted({x.git_commit[:12] or "unknown" for x in of_row})
        if len(row_commits) > 1:
            notes.append(f"- **Runs of different commits** in one row: {name}: "
                         + ", ".join(f"`{shown(c)}`" for c in row_commits))
        dirty = sum(x.git_dirty == "true" for x in of_row)
        if dirty:
            notes.append(f"- **Runs made from uncommitted changes** in one row ({dirty} of {len(of_row)}; "
                         f"their code is not their commit's): {name}")
        if len({x.platform for x in of_row}) > 1:
            notes.append(f"- **Runs of different platforms** in one row: {name} (Provenance lists them)")
    missing_eval = [x.path for x in r.runs if x.final_J is None]
    for path in missing_eval:
        notes.append(f"- No recorded evaluation (the evaluated J is missing from the table for it): `{shown(path)}`")
    if notes:
        lines += ["", "## Notes", ""] + notes
    commits = sorted({(x.git_commit or "unknown") for x in r.runs})
    dirty = Counter(x.git_commit or "unknown" for x in r.runs if x.git_dirty == "true")
    versions = sorted({json.dumps(x.versions, sort_keys=True) for x in r.runs})
    lines += ["", "## Provenance", "",
              "- Records made by gaps-toolkit at commit(s) " + ", ".join(
                  f"`{shown(c[:12])}`" + (f" ({dirty[c]} of them with uncommitted changes)" if dirty[c] else "")
                  for c in commits) + ".",
              *[f"- Versions: {shown(', '.join(f'{k} {v}' for k, v in json.loads(v).items()))}" for v in versions[:3]],
              *[f"- Records computed on: {shown(p or 'a platform the record does not name')} ({n} record"
                f"{'s' if n != 1 else ''})" for p, n in sorted(Counter(x.platform for x in r.runs).items())],
              f"- Report made on {platform.node() or 'this machine'}: {platform.platform()}, "
              f"{os.cpu_count()} cores, Python {platform.python_version()}."]
    return "\n".join(lines) + "\n"


def _duration(seconds) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "—"
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


# -- figures --------------------------------------------------------------------------------------

def draw_figures(runs: list[RunRecord], rows: list[dict], paper: bool) -> dict[str, bytes]:
    """The report's figures: file name -> PNG bytes (nothing is written here)."""
    import matplotlib  # noqa: PLC0415 - the report alone draws

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out: dict[str, bytes] = {}
    by_env: dict[str, list[RunRecord]] = defaultdict(list)
    for r in runs:
        by_env[r.env].append(r)
    for env, group in sorted(by_env.items(), key=lambda kv: ENV_ORDER.index(kv[0]) if kv[0] in ENV_ORDER else 99):
        _learning_curves(plt, out, env, group, rows, paper)
        variants = {path: row["settings"] for row in rows if row["env"] == env for path in row["records"]}
        _final_partitions(plt, out, env, [r for r in group if "theta" in r.policy and not is_cut(r)], variants)
    _final_J_dots(plt, out, rows, runs, paper)
    return out


def _save(fig, out: dict[str, bytes], name: str) -> None:
    png = io.BytesIO()
    fig.savefig(png, dpi=110, format="png")
    out[name] = png.getvalue()


def _settings_line(r: RunRecord) -> str:
    c = r.config
    return f"N={c['batch']}, H={c['horizon']}, gamma={c['gamma']}"


def _row_runs(row: dict, runs: list[RunRecord]) -> list[RunRecord]:
    paths = set(row["records"])
    return [r for r in runs if r.path in paths]


def _row_name(row: dict, paper: bool, sep: str) -> str:
    """How a figure names a row beside its algorithm: with --paper its Table 1 variant, else the
    settings in which it differs from the other rows of its (env, algo); `sep` between the parts."""
    parts = row["variant"].split(" ") if paper else [x for x in row["settings"].split(", ") if x]
    return sep.join(parts)


def _learning_curves(plt, out: dict, env: str, group: list[RunRecord], rows: list[dict], paper: bool) -> None:
    from scipy.stats import t  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    styles = defaultdict(lambda: itertools.cycle(("-", "--", "-.", ":")))  # rows of one algo: other settings
    of_env = [row for row in rows if row["env"] == env]
    # Rows of one algorithm with other settings (a comparison) get colours of their own.
    by_row = len({row["algo"] for row in of_env}) < len(of_env) <= LEGEND_ENTRIES
    palette = itertools.cycle(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    if not any(_row_runs(row, group) for row in of_env):  # every run of the env was cut: no curve to draw
        plt.close(fig)
        return
    for n_row, row in enumerate(of_env):
        algo, runs = row["algo"], _row_runs(row, group)
        if not runs:  # (every run of the row was cut)
            continue
        length = max(len(r.curve) for r in runs)
        curves = np.full((len(runs), length), np.nan)
        for i, r in enumerate(runs):
            curves[i, :len(r.curve)] = r.curve
        count = np.sum(~np.isnan(curves), axis=0)
        mean = np.nanmean(curves, axis=0)
        colour = next(palette) if by_row else ALGO_COLORS.get(algo, None)
        x = np.arange(length)
        c = runs[0].config
        step = f"{c['optimizer']} {c['step_size']:g}"
        name = _row_name(row, paper, ", ")
        seeds = f"{len(runs)} seed{'s' if len(runs) != 1 else ''}"
        if paper:
            label = f"{algo} {name} ({seeds}; {step})"
        else:
            label = f"{algo} ({seeds}; {step}{', ' + name if name else ''})"
        label = label if n_row < LEGEND_ENTRIES else None
        ax.plot(x, mean, color=colour, lw=1.4, ls=next(styles[algo]), label=label)
        if len(runs) >= MIN_SEEDS_FOR_BAND:  # the band only where 3 or more seeds have the iteration
            with np.errstate(invalid="ignore", divide="ignore"):
                sd = np.nanstd(curves, axis=0, ddof=1)
                ok = count >= MIN_SEEDS_FOR_BAND
                half = np.where(ok, t.ppf(0.975, np.maximum(count - 1, 1)) * sd / np.sqrt(np.maximum(count, 1)), np.nan)
            ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.2, lw=0)
        elif len(runs) > 1 and len(of_env) <= LEGEND_ENTRIES:
            for curve in curves:
                ax.plot(x, curve, color=colour, lw=0.7, alpha=0.5)
        for k in sorted({k for r in runs for k in r.split_iterations}):  # expansions: where any seed split
            ax.axvline(k, color=colour, alpha=0.25, lw=0.6, ls=":")
    if len(of_env) > LEGEND_ENTRIES:
        ax.plot([], [], " ", label=f"... and {len(of_env) - LEGEND_ENTRIES} more rows (report.md)")
    bests = sorted({row["J_star_exact"] for row in rows if row["env"] == env and row["J_star_exact"] is not None})
    if len(bests) <= 3:  # (one per sigma, H, gamma)
        sigmas = defaultdict(set)  # which rows' noise each J* is for (it depends on sigma)
        for row in of_env:
            for r in _row_runs(row, group):
                sigmas[row["J_star_exact"]].add(float(r.config["sigma"]))
        for best in bests:
            of_best = ", ".join(f"{s:.4g}" for s in sorted(sigmas[best]))
            ax.axhline(best, color="k", lw=0.9, ls="--",
                       label=f"exact best linear J* = {best:.4g}" + (f" (σ = {of_best})" if of_best else ""))
    else:
        ax.axhspan(bests[0], bests[-1], color="k", alpha=0.08, lw=0,
                   label=f"exact best linear J*: {bests[0]:.4g} to {bests[-1]:.4g} ({len(bests)} settings)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("J: batch-mean discounted return")
    ax.set_title(f"{env}: learning curves ({_settings_line(group[0])}), mean and 95% band over seeds\n"
                 f"(fewer than {MIN_SEEDS_FOR_BAND} seeds: each seed's own curve); dotted: expansions", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    _save(fig, out, f"learning-{env}.png")
    plt.close(fig)


def _final_partitions(plt, out: dict, env: str, runs: list[RunRecord], variants: dict[str, str]) -> None:
    """The final GAPS policies of `runs`; runs of other settings (`variants`: path -> the row's
    settings label) are told apart by colour (1-D) or named in their panel (2-D)."""
    if not runs:
        return
    dims = len(runs[0].policy["low"][0])
    if dims not in (1, 2):
        return None
    runs = sorted(runs, key=lambda r: r.seed)
    if dims == 1:
        fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
        lo, hi = STATE_RANGES_1D.get(env, (None, None))
        if lo is None:
            cuts = [v for r in runs for v in np.asarray(r.policy["high"], dtype=float)[:, 0] if math.isfinite(v)]
            lo, hi = (min(cuts) - 1.0, max(cuts) + 1.0) if cuts else (-1.0, 1.0)
        labels = sorted({variants.get(r.path, "") for r in runs})
        # One variant and few seeds: a coloured line per seed. Else a colour per variant, its seeds'
        # lines together (faint when many), one legend entry each.
        apart = len(runs) <= SEEDS_DRAWN_APART and len(labels) == 1
        together: dict[str, list[np.ndarray]] = defaultdict(list)
        for r in runs:
            low, high, theta = (np.asarray(r.policy[k], dtype=float) for k in ("low", "high", "theta"))
            order = np.argsort(np.clip(low[:, 0], lo, hi))
            xs, ys = [], []
            for m in order:
                a, b = max(low[m, 0], lo), min(high[m, 0], hi)
                xs += [a, b]
                ys += [theta[m, 0], theta[m, 0]]
            n = len(theta)
            if apart:
                ax.plot(xs, ys, lw=1.2, label=f"seed {r.seed} ({n} region{'s' if n != 1 else ''})")
            else:
                together[variants.get(r.path, "")].append(np.column_stack([xs, ys]))
        if together:
            from matplotlib.collections import LineCollection  # noqa: PLC0415

            colours = itertools.cycle(plt.rcParams["axes.prop_cycle"].by_key()["color"]) if len(labels) > 1 \
                else itertools.repeat(ALGO_COLORS["gaps"])
            for i, (label, lines) in enumerate(sorted(together.items())):
                colour = next(colours)
                ax.add_collection(LineCollection(lines, lw=0.8, color=colour, alpha=max(0.03, min(0.8, 5 / len(lines)))))
                seeds = f"{len(lines)} seeds, one faint line each" if len(lines) > 1 else "1 seed"
                if i < LEGEND_ENTRIES:
                    ax.plot([], [], lw=0.8, color=colour, label=f"{label}: {seeds}" if label else seeds)
            if len(together) > LEGEND_ENTRIES:
                ax.plot([], [], " ", label=f"... and {len(together) - LEGEND_ENTRIES} more rows (report.md)")
            ax.autoscale_view()
        ax.set_xlabel("state s")
        ax.set_ylabel("mean action of the region")
        ax.set_title(f"{env}: final GAPS policies (piecewise constant), one line per seed"
                     + ("; colour: the row's settings" if len(labels) > 1 else ""), fontsize=9)
        ax.legend(fontsize=7, ncol=2 if apart else 1, loc="best" if apart else "upper right")
        ax.grid(alpha=0.3)
    else:
        seeds_total, runs = len(runs), runs[:PANELS]
        cols = min(len(runs), 5)
        rows = math.ceil(len(runs) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows + 0.6), squeeze=False,
                                 constrained_layout=True)
        norms = [np.linalg.norm(np.asarray(r.policy["theta"]), axis=1) for r in runs]
        vmax = max(float(n.max()) for n in norms) or 1.0
        cmap = plt.get_cmap("viridis")
        bound = 5.0  # LQR's start states are in [-5, 5]^2
        for ax, r, norm in zip(axes.flat, runs, norms):
            low, high = (np.clip(np.asarray(r.policy[k], dtype=float), -bound, bound) for k in ("low", "high"))
            for m in range(len(low)):
                ax.add_patch(plt.Rectangle((low[m, 0], low[m, 1]), high[m, 0] - low[m, 0], high[m, 1] - low[m, 1],
                                           facecolor=cmap(norm[m] / vmax), edgecolor="k", lw=0.5))
            ax.set_xlim(-bound, bound)
            ax.set_ylim(-bound, bound)
            variant = variants.get(r.path, "")
            ax.set_title(f"seed {r.seed}: {len(low)} region{'s' if len(low) != 1 else ''}"
                         + (f"\n{variant}" if len(set(variants.values())) > 1 else ""), fontsize=8)
            ax.set_xlabel("s[0]", fontsize=8)
            ax.set_ylabel("s[1]", fontsize=8)
        for ax in list(axes.flat)[len(runs):]:
            ax.axis("off")
        mappable = plt.cm.ScalarMappable(norm=plt.Normalize(0, vmax), cmap=cmap)
        fig.colorbar(mappable, ax=axes, label="|mean action| of the region", shrink=0.8)
        fig.suptitle(f"{env}: final GAPS partitions (clipped to [-5, 5]^2)"
                     + (f"; the {len(runs)} lowest of {seeds_total} seeds" if seeds_total > len(runs) else ""),
                     fontsize=9)
    _save(fig, out, f"partitions-{env}.png")
    plt.close(fig)


def _final_J_dots(plt, out: dict, rows: list[dict], runs: list[RunRecord], paper: bool) -> None:
    envs = [e for e in ENV_ORDER if any(r["env"] == e for r in rows)] + sorted(
        {r["env"] for r in rows} - set(ENV_ORDER))
    widths = [max(2, sum(row["env"] == env for row in rows)) for env in envs]  # one column per row
    inches = [1.3 * w if w <= LABELLED_COLUMNS else 16.0 for w in widths]  # (many: numbered, packed)
    lines: list[list[int]] = [[]]  # the envs' panels, wrapped into lines of at most FIGURE_WIDTH inches
    for i, w in enumerate(inches):
        if lines[-1] and sum(inches[j] for j in lines[-1]) + w > FIGURE_WIDTH:
            lines.append([])
        lines[-1].append(i)
    width = max(sum(inches[j] for j in line) for line in lines) + 0.5
    fig = plt.figure(figsize=(width, 3.8 * len(lines)), constrained_layout=True)
    panels = []
    for line, sub in zip(lines, np.atleast_1d(fig.subfigures(len(lines), 1))):
        share = sum(inches[j] for j in line) + 0.5
        spec = sub.add_gridspec(1, len(line) + 1, width_ratios=[inches[j] for j in line] + [max(width - share, 1e-3)])
        panels += [sub.add_subplot(spec[0, k]) for k in range(len(line))]
        panels[-len(line)].set_ylabel("evaluated J (final policy, fresh episodes)")
    for ax, env in zip(panels, envs):
        of_env = [row for row in rows if row["env"] == env]
        for i, row in enumerate(of_env):
            algo = row["algo"]
            values = [r.final_J for r in _row_runs(row, runs) if r.final_J is not None]
            jitter = np.linspace(-0.12, 0.12, len(values)) if len(values) > 1 else np.zeros(len(values))
            ax.scatter(i + jitter, values, color=ALGO_COLORS.get(algo), s=18, zorder=3)
            if math.isfinite(row["J_mean"]):
                ax.hlines(row["J_mean"], i - 0.25, i + 0.25, color="k", lw=1.2, zorder=4)
            if paper and row.get("paper_J") is not None:
                ax.scatter([i + 0.3], [row["paper_J"]], marker="*", color="gray", s=60, zorder=3,
                           label="paper" if i == 0 else None)
        if len(of_env) <= LABELLED_COLUMNS:
            names = [_row_name(row, paper, "\n") for row in of_env]
            ax.set_xticks(range(len(of_env)), [row["algo"] + (f"\n{n}" if n else "") for row, n in zip(of_env, names)],
                          fontsize=7 if any(names) else None)
        else:  # too many to name: numbered in the order of report.md's table
            ax.set_xlabel(f"row of {env} in report.md's table (1-{len(of_env)}; red: gaps, blue: gpomdp)", fontsize=8)
            ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v + 1:.0f}"))
        ax.set_xlim(-0.6, len(of_env) - 0.4)
        ax.set_title(env, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("evaluated J per seed (dots), mean (bar)" + (", the paper's value (star)" if paper else ""), fontsize=9)
    _save(fig, out, "final-J.png")
    plt.close(fig)
