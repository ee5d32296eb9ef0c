"""The `gaps` command line. `gaps train` flags are generated from `gaps.config.Config`.

This module is the composition root: it wires the algorithm (`gaps`) to the sinks
(`recorders`) and to the analyses (`replay`). It lives in `replay`, the one package that sits
above both others, so that every import arrow points one way: gaps <- recorders <- replay.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import re
import shutil
import signal
import sys
import time
import types
import typing
from dataclasses import MISSING, fields
from pathlib import Path

import numpy as np

from gaps import cpu_dispatch
from gaps.config import Config, ConfigError
from gaps.envs import ENV_NAMES, did_you_mean, env_preset, make_env
from gaps.events import IterationDone, RunStarted, SplitApplied, Tee
from gaps.lqr_exact import NotComputable, best_linear_policy, expected_return
from gaps.split_test import CORRECTIONS, SPLIT_TESTS
from gaps.train import TrainingDiverged, TrainState, train
from recorders.mcap_recorder import (FSYNC_POLICIES, RECORD_BATCHES, McapRecorder, RecordingExists,
                                     RecordingWriteError, default_recording_path, git_state)
from recorders.output import check_name
from recorders.rerun_recorder import RerunRecorder, rerun_path_for
from recorders.mcap_reader import RecordingError
from recorders.rerun_live import LiveViewer, follow
from recorders.rerun_view import ViewError, has_display, stale_reason, to_rerun, view

from ._startup import is_gaps_command
from .calibrate import NULLS
from .commands import WRITE_ERRNOS, WRITE_FAILED, run_command
from .rounding import ULP_BOUND
from .run import RUN_COLUMNS, SERIES_COLUMNS
from .resume import NothingToResume, ResumeError, prepare_resume
from .report import ENV_ORDER as TABLE1_ENVS
from .report import ReportError, left_out_copy, report, shown
from .sweep import (EXECUTORS, SWEEP_FILE, RecordOptions, SweepError, SweepWriteError, parse_list, parse_out, parse_seeds,
                    plan, sweep)

DESCRIPTION = """\
GAPS (Gradient-based Adaptive Policy Search) and the GPOMDP baseline.

GAPS starts from one constant Gaussian policy over the whole state space, optimizes it with
GPOMDP until the gradient is indistinguishable from noise, then splits the region whose
gradient varies most at the state where the post-split gradients (computed from the same
samples, Lemma 3.1) point in significantly opposite directions, and repeats.
"""




EXIT_CODES = """\
exit status: 0 done; 1 training diverged; 2 refused (a bad flag, value or path: nothing written);
74 the record could not be written (full disk, I/O error: the file is kept and reads up to its
last complete iteration); 128+N stopped by signal N after finishing the iteration and the files
(130 Ctrl-C, 143 SIGTERM, 129 SIGHUP)."""


class _Parser(argparse.ArgumentParser):
    """Errors are one line and exit code 2; a mistyped choice gets the nearest one suggested."""

    def error(self, message: str) -> typing.NoReturn:
        mistyped = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if mistyped:  # "...: invalid choice: 'gap'; did you mean 'gaps'? (choose from 'gaps', 'gpomdp')"
            hint = did_you_mean(mistyped.group(1), re.findall(r"'([^']*)'", mistyped.group(2)))
            message = message[:mistyped.start(2) - len(" (choose from ")] + hint + message[mistyped.start(2) - len(" (choose from "):]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def version_text() -> str:
    """The installed version, and the commit of the checkout it runs from (if it is one)."""
    try:
        version = importlib.metadata.version("gaps-toolkit")
    except importlib.metadata.PackageNotFoundError:
        version = "(not installed as a package)"
    git = git_state()
    commit = (f"commit {git['git_commit'][:12]}" + (", with uncommitted changes" if git["git_dirty"] == "true" else "")
              if git["git_commit"] else git["git_dirty"])
    return f"gaps-toolkit {version} ({commit}; Python {sys.version.split()[0]})"


class _Version(argparse.Action):
    """--version: computed only when asked (it runs git)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(version_text())
        parser.exit(0)


def _field_type(annotation, hints: dict | None = None) -> type:
    """int | None -> int, etc. (annotations are strings under `from __future__ import annotations`)."""
    hint = (hints or typing.get_type_hints(Config))[annotation] if isinstance(annotation, str) else annotation
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    return hint


def _add_config_flags(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    hints = typing.get_type_hints(Config)  # once: evaluating them is most of the parser's start-up
    for f in fields(Config):
        if f.name in skip:
            continue
        kind = _field_type(f.name, hints)
        default = f.default if f.default is not MISSING else None
        shown = "the preset" if default is None else (f"{default:.4g}" if isinstance(default, float) else default)
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=kind,
            default=default,
            choices=f.metadata.get("choices"),
            metavar=None if f.metadata.get("choices") else f.name.upper(),
            help=f.metadata["help"] if "default:" in f.metadata["help"] else f"{f.metadata['help']} (default: {shown})",
        )


def _add_record_format_flags(group) -> None:
    group.add_argument("--record-batches", choices=RECORD_BATCHES, default="all",
                       help="which iterations keep their samples (/iteration/batch): all, searches (only where a split "
                       "search ran, and the earlier batches a pooled search used (--split-window), on /split/batch: "
                       "every split decision can still be re-checked from its samples; gradients, "
                       "parameters and scalars are kept at every iteration) or none (default: all)")
    group.add_argument("--record-dtype", choices=("float64", "float32"), default="float64",
                       help="precision of the recorded states and actions; everything else is always "
                       "float64 (default: float64, exact)")
    group.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                       help="MCAP chunk compression (default: zstd; see docs/recording-format.md)")


def _add_sweep_parser(sub) -> None:
    p = sub.add_parser(
        "sweep", help="many runs at once: environments x algorithms x seeds, on local processes or Ray",
        description="Train every (env, algo, seed) into DIR/<env>-<algo>-seed<k>.mcap and keep DIR/sweep.json up to "
        "date (command line, every run's resolved config, status, wall time). Running it again skips complete "
        "records, continues incomplete ones exactly (gaps resume) and refuses records made with other settings. "
        "Every gaps train setting applies to every run; settings left unset come from each environment's preset. "
        "Then: gaps report DIR.",
        epilog="exit status: 0 every run done; 1 a run failed; 2 refused (a bad flag, another sweep writing into DIR, "
        "records made with other settings: nothing started); 74 the disk filled up (the sweep stopped, sweep.json "
        "says where every run stands: make room and run it again); 130 interrupted (run it again to continue).",
    )
    p.add_argument("--env", required=True, metavar="ENVS", help="comma-separated environments, e.g. lqr1d,minigolf")
    p.add_argument("--algo", default="gaps,gpomdp", metavar="ALGOS", help="comma-separated: gaps, gpomdp "
                   "(default: both)")
    p.add_argument("--seeds", default="5", metavar="SEEDS", help="a count (5: seeds 0-4), a range (3-7) or a list "
                   "(0,4,9) (default: 5)")
    _add_no_seed_flag(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory of the records (created if missing); on a "
                   "Ray cluster, storage every node sees")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="K",
                   help=f"runs at once (default: the number of cores, {os.cpu_count()}); MuJoCo runs use one "
                   "simulation thread each unless --threads says otherwise")
    p.add_argument("--executor", choices=EXECUTORS, default="local", help="local: a process pool on this machine "
                   "(default); ray: one Ray task per run, on a local Ray instance or on --ray-address")
    p.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster: auto or HOST:PORT (default: start "
                   "a local instance)")
    p.add_argument("--force", action="store_true", help="re-run records that exist, also those with other settings")
    _add_sweep_recording_flags(p, live=True)
    _add_config_flags(p.add_argument_group("settings of every run (as gaps train)"), skip=("env", "algo", "seed"))


def _add_reproduce_parser(sub) -> None:
    p = sub.add_parser(
        "reproduce", help="reproduce a result of the paper: table1",
        description="gaps reproduce table1: gaps sweep over the paper's Table 1 (LQR 1-D, LQR 2-D, Minigolf, "
        "Swimmer, HalfCheetah, Ant x GAPS, GPOMDP, with the presets of appendix C), then gaps report --paper. "
        "Safe to run again: finished runs are kept, interrupted ones continued.",
    )
    p.add_argument("what", choices=("table1",), metavar="table1")
    p.add_argument("--envs", default=",".join(TABLE1_ENVS), metavar="ENVS",
                   help=f"a subset of the table's environments (default: all: {','.join(TABLE1_ENVS)})")
    p.add_argument("--seeds", default="5", metavar="SEEDS", help="a count, range or list (default: 5)")
    _add_no_seed_flag(p)
    p.add_argument("--out", default="recordings/table1", metavar="DIR", help="default: recordings/table1")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="K", help="runs at once "
                   "(default: the number of cores)")
    p.add_argument("--executor", choices=EXECUTORS, default="local", help="local (default) or ray")
    p.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster (default: a local instance)")
    _add_sweep_recording_flags(p)
    _add_config_flags(p.add_argument_group("settings of every run (as gaps sweep; default: the paper's presets; "
                                           "e.g. --iterations 5 --eval-episodes 100 for a quick smoke run of the "
                                           "whole pipeline, which is then not Table 1)"), skip=("env", "algo", "seed"))


def _add_no_seed_flag(p) -> None:
    """--seed N would be read as an abbreviation of --seeds N (seeds 0..N-1); it is refused instead."""
    p.add_argument("--seed", help=argparse.SUPPRESS)


def _refuse_seed(args) -> None:
    if args.seed is not None:
        raise SweepError(f"--seed: a sweep takes --seeds (a count, a range 3-7 or a list 0,4,9); for seed {args.seed} "
                         f"alone: --seeds {args.seed}-{args.seed}")


def _add_sweep_recording_flags(p, live: bool = False) -> None:
    rec = p.add_argument_group("recording")
    _add_record_format_flags(rec)
    rec.add_argument("--no-rerun", action="store_true", help="do not write the Rerun views (.rrd)")
    if live:
        p.add_argument("--live-web", action="store_true", help="serve the web viewer on 127.0.0.1 and stream every run "
                       "to it, one recording per run (env/algo/seed); runs on other machines of a Ray cluster cannot "
                       "reach it. It keeps serving after the sweep until Ctrl-C")
    p.add_argument("--quiet", action="store_true", help="no progress, only errors")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="gaps", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_Version, help="the version of gaps-toolkit and the commit it runs from")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    train_p = sub.add_parser(
        "train",
        help="train a policy with GAPS or GPOMDP",
        description="Train with GAPS or GPOMDP; progress on stderr, a summary at the end. "
        "Environment presets (horizon, gamma, step size, iterations) follow the paper's "
        "appendix C; every flag left at 'the preset' is filled from it.",
        epilog=EXIT_CODES,
    )
    _add_config_flags(train_p)
    rec = train_p.add_argument_group("recording")
    rec.add_argument("--out", metavar="PATH", help="write the record to PATH.mcap (default: "
                     "recordings/<env>-<algo>-seed<seed>-<UTC time>.mcap under the current directory)")
    rec.add_argument("--force", action="store_true", help="replace an existing recording (never one that another "
                     "process is writing; the old file stays until the new run has started)")
    _add_record_format_flags(rec)
    rec.add_argument("--fsync", choices=FSYNC_POLICIES, default="close",
                     help="when the record is forced to disk: at close (also after Ctrl-C or SIGTERM), or also "
                     "after every iteration; a crash never loses a completed iteration either way, a power "
                     "failure may lose what was written since the last fsync (default: close)")
    rec.add_argument("--no-record", action="store_true", help="train without writing a recording")
    rec.add_argument("--no-rerun", action="store_true", help="do not write PATH.rrd, the Rerun view of the run "
                     "(see docs/rerun.md); the MCAP record is written either way")
    live = train_p.add_argument_group("watching the run live (docs/rerun.md)")
    watch = live.add_mutually_exclusive_group()
    watch.add_argument("--live", action="store_true", help="open the native Rerun viewer and stream every iteration "
                       "to it as it happens (needs a display; the .rrd is written as usual)")
    watch.add_argument("--live-web", action="store_true", help="serve the web viewer on 127.0.0.1, print its URL and "
                       "stream the run to it; it keeps serving after the run until Ctrl-C")
    train_p.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    resume = sub.add_parser(
        "resume", help="continue a run from its record (cut by a crash, Ctrl-C or a full disk), exactly",
        description="Continue the run recorded in RUN.mcap from the end of its last complete iteration, with the "
        "record's settings. The continued record is identical (every message but the wall clock) to the record of "
        "the same run never interrupted (on a machine with the same numerical paths: docs/reproducibility.md); "
        "it replaces RUN.mcap (atomically, once it holds every iteration RUN.mcap "
        "held) unless --out is given. See docs/resume.md.",
    )
    resume.epilog = EXIT_CODES
    resume.add_argument("run", metavar="RUN.mcap")
    resume.add_argument("--iterations", type=int, metavar="N", help="run to N iterations in all (default: the "
                        "record's setting); more than recorded extends a finished run")
    resume.add_argument("--out", metavar="NEW.mcap", help="write the continued record to NEW.mcap and leave RUN.mcap "
                        "as it is")
    resume.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    resume.add_argument("--no-rerun", action="store_true", help="do not rebuild the Rerun view (.rrd) from the record")
    resume.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    _add_sweep_parser(sub)
    rep = sub.add_parser(
        "report", help="a report of chosen records or of every record under DIR: table, CSV, JSON, figures "
        "(reads records only)",
        description="Read the records named - files and folders in any mix, a folder standing for every *.mcap under "
        "it - with no training and no simulation, and write report.md, report.csv, report.json and figures/*.png: "
        "per (env, algo) the seeds, the evaluated J (each run's recorded evaluation of its final policy) with a 95% "
        "t-interval over seeds, the batch J of the last 10 iterations, parameters, splits, iterations and wall "
        "time; learning curves, final partitions and evaluated J per seed. A record that cannot be read is named "
        "and left out. Compare chosen runs: gaps report runs/a.mcap other/b.mcap --out cmp/",
    )
    rep.add_argument("inputs", nargs="+", metavar="RECORD_OR_DIR", help="records (.mcap) and folders of records")
    rep.add_argument("--out", metavar="DIR", help="where the report goes (created if missing; default: the folder "
                     "when one folder is given, else a new folder beside the first input, report-<its name>"
                     "[-and-N-more])")
    rep.add_argument("--paper", action="store_true", help="put the paper's Table 1 value and d beside each row, name "
                     "each row's variant (preset, pooled, public-code or the settings that differ from the preset) "
                     "and write table1.csv beside report.csv: env, algo, variant, seeds, J and its interval, d, "
                     "splits, paper J and d, and of the seeds those with an evaluated J (J_seeds)")
    _add_reproduce_parser(sub)
    _add_replay_parser(sub)
    sub.add_parser("envs", help="list the environments and their presets (appendix C)",
                   description="The environments and the settings their presets fill in.")
    view = sub.add_parser("view", help="open the Rerun viewer on a run (RUN.rrd, RUN.mcap or RUN)",
                          description="Open the Rerun viewer on a run: a .rrd, a .mcap (its .rrd, or one built from "
                          "it) or the common stem. The native viewer needs a display; --web serves the web viewer "
                          "on 127.0.0.1 and prints the URL to open.")
    view.add_argument("run", metavar="RUN")
    view.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1")
    view.add_argument("--port", type=int, help="web viewer port (default: 9090, or a free one)")
    view.add_argument("--data-port", type=int, help="port that serves the .rrd file to the page (default: 9091, or a free one)")
    view.add_argument("--follow", action="store_true", help="follow RUN.mcap while another process writes it (gaps "
                      "train, resume, a sweep's worker): stream it from its start, each iteration once it is complete "
                      "in the record, and keep the view when the writer ends or dies; Ctrl-C stops")
    view.add_argument("--grpc-port", type=int, help="with --follow: port of the viewer's gRPC server (default: 9876, "
                      "or a free one)")
    return parser


def _add_replay_parser(sub) -> None:
    replay = sub.add_parser(
        "replay", help="inspect a recording: rebuild policies, re-check split decisions, what-if, diff",
        description="Offline analysis of a recording (RUN.mcap). Errors are one line with exit code 2.",
    )
    cmds = replay.add_subparsers(dest="replay_command", metavar="SUBCOMMAND", parser_class=_Parser, required=True)

    def command(name: str, help: str):
        p = cmds.add_parser(name, help=help, description=help)
        p.add_argument("--json", action="store_true", help="machine-readable output")
        return p

    def which(p, required: bool = True):
        g = p.add_mutually_exclusive_group(required=required)
        g.add_argument("--iteration", type=int, metavar="K",
                       help="the policy that collected batch K (K = number of iterations: the final policy"
                       + (", the default)" if not required else ")"))
        g.add_argument("--epoch", type=int, metavar="E",
                       help="the converged policy of epoch E (the one that acted when its expansion was decided; "
                       "the final policy for the last epoch)")

    p = command("info", "env, algorithm, seed, iterations, epochs, expansions, the batch J (last 10) and the "
                "evaluated J (recorded evaluation, 95 percent CI), parameters, whether the file is complete, cut "
                "short, being written or damaged (then exit 1: a complete file's CRCs are checked), the platform")
    p.add_argument("run", metavar="RUN.mcap")
    p = command("searches", "one line per recorded split search: index (the N of whatif --search N), iteration, epoch, "
                "region, axis, candidates, tested, valid, chosen threshold, its Rayleigh p, the smallest p")
    p.add_argument("run", metavar="RUN.mcap")
    p = command("policy", "the policy at an iteration or epoch; JSON: {iteration, sigma, regions: [{low, high, "
                "theta}]} (null bounds are unbounded) or {iteration, sigma, K}")
    p.add_argument("run", metavar="RUN.mcap")
    which(p)
    p = command("recheck", "re-run every recorded split decision on its stored batch; decisions (valid candidates, "
                "the chosen one and its threshold, found or not, the partition, policy parameters) are compared "
                "exactly, computed values (gradients, statistics, p-values) in ulps; exit 0 iff every decision "
                f"reproduces and every value is within {ULP_BOUND:.0f} ulps (docs/reproducibility.md)")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("--exact", action="store_true", help="exit 0 only if every recorded number reproduces bit for bit")
    p = command("whatif", "re-run one recorded split search with other settings")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("--search", type=int, required=True, metavar="N",
                   help="index of the search in record order (0-based; `gaps replay searches RUN.mcap` lists them)")
    p.add_argument("--alpha", type=float, help="significance level (default: the recorded one)")
    p.add_argument("--split-test", choices=SPLIT_TESTS, help="the split test (default: the recorded one)")
    p.add_argument("--split-correction", choices=CORRECTIONS,
                   help="multiple-testing correction over the candidates (default: the recorded one)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--candidates", type=int, metavar="C", help="sample C new candidates (default: the recorded ones)")
    g.add_argument("--all-states", action="store_true", help="every visited state in the region")
    g.add_argument("--grid", type=int, metavar="G", help="G evenly spaced thresholds over the visited range")
    p.add_argument("--axis", type=int, help="another split axis")
    p.add_argument("--region", type=int, help="another region (at that iteration)")
    p.add_argument("--seed", type=int, default=0, help="seed for newly sampled candidates (default: 0)")
    p.add_argument("--split-window", type=int, metavar="K",
                   help="pool the last K batches of the search's convergence window, importance-weighted (1: its "
                   "own batch alone), as far as the record holds them (--record-batches all: every batch; searches: "
                   "those the recorded search pooled) (default: the recorded run's)")
    p.add_argument("--plot", metavar="PNG", help="write a plot of the statistic along the thresholds")
    p = command("calibrate", "is a recorded split decision more than chance? Re-run the recorded test (or "
                "another) on every search's stored left/right gradients under a null built from the same samples, "
                "and compare the observed valid candidates with the null's")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("--null", choices=NULLS, default="sign-flip",
                   help="sign-flip: each trajectory's right gradient times a random sign, the same for every "
                   "candidate of a search; permute: right gradients re-paired with a random permutation of the "
                   "trajectories (default: sign-flip)")
    p.add_argument("--draws", type=int, default=200, metavar="D", help="null draws per search (default: 200)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="search s draws from SeedSequence(S, spawn_key=(s,)); exact under a given seed (default: 0)")
    p.add_argument("--split-test", choices=SPLIT_TESTS, help="calibrate this test instead of the recorded one")
    p.add_argument("--split-correction", choices=CORRECTIONS, help="with this correction instead of the recorded one")
    p.add_argument("--alpha", type=float, help="at this level instead of the recorded one")
    p.add_argument("--plot", metavar="PNG", help="write a plot of observed vs null valid candidates per search")
    p = command("truth", "ground truth for recorded searches by fresh rollouts of the policy that acted: expected "
                "left/right gradients of every candidate with 95 percent intervals, whether eq. 38 truly holds, the "
                "first-order improvement of splitting there, against the recorded decisions. Cost: about 2 s per "
                "search for lqr1d at 100000 episodes; MuJoCo tasks simulate episodes x H steps per search")
    p.add_argument("run", metavar="RUN.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--search", type=int, metavar="K", help="index of the search in record order (0-based)")
    g.add_argument("--all", action="store_true", help="every recorded search")
    p.add_argument("--episodes", type=int, default=100_000, metavar="N", help="fresh episodes per search (default: 100000)")
    p.add_argument("--seed", type=int, metavar="S", help="episodes from SeedSequence(S, spawn_key=(iteration, 3, attempt)) "
                   "(default: the run's seed)")
    p = command("evaluate", "fresh episodes of a rebuilt policy: J with a 95 percent CI. With no options: the final "
                "policy on the run's own evaluation stream, which reproduces the recorded /run/evaluation exactly")
    p.add_argument("run", metavar="RUN.mcap")
    which(p, required=False)
    p.add_argument("--episodes", type=int, metavar="N",
                   help="number of fresh episodes (default: those of the recorded evaluation, else the preset's: "
                   "10000 for LQR and Minigolf, 200 for MuJoCo)")
    p.add_argument("--seed", type=int, metavar="S", help="seed of the evaluation stream SeedSequence(S, spawn_key=(k, 2)) "
                   "for the policy after k iterations (default: the run's seed)")
    p = command("to-rerun", "build the Rerun view (.rrd) of a recording, through the same code as live recording")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("-o", "--out", metavar="OUT.rrd", help="default: RUN.rrd next to RUN.mcap")
    p.add_argument("--force", action="store_true", help="overwrite an existing OUT.rrd")
    p.add_argument("--color-by", default="norm", metavar="C",
                   help="what fills a region of a 2-D partition: 'norm' (|action mean|, the default) or an action "
                   "component index")
    p = command("export", f"one row per iteration ({', '.join(RUN_COLUMNS + SERIES_COLUMNS)}: the columns in the "
                "file's order; run, env, algo, seed name the record) to a CSV or Parquet file, for pandas & co; needs "
                "pandas (and pyarrow for Parquet): pip install 'gaps-toolkit[analysis]'")
    p.add_argument("run", metavar="RUN.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="FILE", help="write CSV")
    g.add_argument("--parquet", metavar="FILE", help="write Parquet (pyarrow)")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    p = command("diff", "compare two recordings message by message: identical (but for the wall clock), equal up "
                "to rounding (every decision identical, computed values within some ulps: another CPU's last bits), "
                "or different; names the first differing field, both values and the size of the difference. Exit 0 "
                "if identical (or within --tolerance), 1 if not")
    p.add_argument("a", metavar="A.mcap")
    p.add_argument("b", metavar="B.mcap")
    p.add_argument("--tolerance", type=float, metavar="ULPS", help="exit 0 also when every decision is identical and "
                   f"every computed value is within ULPS ulps (the documented bound: {ULP_BOUND:.0f}; "
                   "docs/reproducibility.md)")


class StopNow(KeyboardInterrupt):
    """Raised by `StopRequest` to stop training now. A subclass, so that code catching Ctrl-C
    (gaps.train records the run as interrupted) handles it alike; and not KeyboardInterrupt
    itself, because CPython makes the process exit by SIGINT at the end whenever a
    KeyboardInterrupt crossed certain C frames (e.g. an import running when the signal came),
    even after the CLI handled it and returned its exit code."""


class StopRequest:
    """Ctrl-C, SIGTERM and SIGHUP during `gaps train` (batch schedulers and Ray stop work with SIGTERM).

    While training, the first signal stops after the current iteration is recorded and the files
    are complete; a second one stops at once, but never inside a recorder call (`guard`): it takes
    effect when that call returns, so no file is left half-written. While the files are closed
    (`closing`) signals are only counted, and afterwards (`finishing`) one stops the final
    evaluation; before training (`starting`, e.g. while `gaps resume` copies a record) one stops at once. Placed last in the recorder chain, it raises KeyboardInterrupt only once every
    recorder has the completed iteration. The exit code is 128 + the first signal's number.
    """

    SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))

    def __init__(self) -> None:
        self.signum: int | None = None  # the first signal received
        self.requested = False
        self.phase = "training"  # training -> closing -> finishing
        self._stop_now_raised = False
        self._critical = 0
        self._pending = False
        self._previous: dict = {}

    def __enter__(self) -> "StopRequest":
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self.phase == "closing":
            return
        if self.phase in ("starting", "finishing"):
            raise StopNow
        if not self.requested:
            self.requested = True
            name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            print(f"\ngaps train: {name}: stopping after this iteration ({name} again to stop now)",
                  file=sys.stderr, flush=True)
        elif not self._stop_now_raised:
            self._stop_now_raised = True  # once: later signals cannot make it stop sooner
            if self._critical:
                self._pending = True
            else:
                raise StopNow

    def guard(self, recorder) -> "_Guarded":
        """`recorder`, whose calls a "stop now" cannot interrupt (it takes effect when they return)."""
        return _Guarded(recorder, self)

    def record(self, event) -> None:
        if self.requested and isinstance(event, IterationDone):
            raise StopNow

    def close(self) -> None:
        pass


class _Guarded:
    def __init__(self, recorder, stop: StopRequest) -> None:
        self.recorder, self.stop = recorder, stop

    def _call(self, method, *args) -> None:
        stop = self.stop
        stop._critical += 1
        try:
            method(*args)
        finally:
            stop._critical -= 1
        if stop._pending and not stop._critical:
            stop._pending = False
            raise StopNow

    def record(self, event) -> None:
        self._call(self.recorder.record, event)

    def close(self) -> None:
        self._call(self.recorder.close)


class ProgressPrinter:
    """A recorder that prints progress lines to a stream (stderr)."""

    def __init__(self, stream=sys.stderr, every_seconds: float = 1.0, quiet: bool = False, total: int = 0,
                 first: int = 0) -> None:
        self.stream, self.every, self.quiet = stream, every_seconds, quiet
        self.start = self.last = time.monotonic()
        self.total, self.first = total, first  # first: the iteration this process starts at
        self.last_iteration: IterationDone | None = None

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(text, file=self.stream, flush=True)

    def record(self, event) -> None:
        if isinstance(event, RunStarted):
            self.total = event.config.iterations
            c = event.config
            noise = "" if event.discrete_actions else f", sigma={c.sigma:.4g}"
            schedule = "" if c.step_schedule == "constant" else f" ({c.step_schedule})"
            self._say(
                f"gaps train: {c.algo} on {c.env} (dS={event.state_dim}, dA={event.action_dim}), "
                f"N={c.batch}, H={c.horizon}, gamma={c.gamma}{noise}, "
                f"{c.optimizer} step {c.step_size}{schedule}, {c.iterations} iterations, seed {c.seed}"
            )
        elif isinstance(event, SplitApplied):
            self._say(
                f"  iteration {event.iteration}: split region {event.region} at s[{event.axis}] <= "
                f"{event.threshold:.4g} -> {event.partition.n_regions} regions"
            )
        elif isinstance(event, IterationDone):
            self.last_iteration = event
            now = time.monotonic()
            if now - self.last >= self.every or event.iteration + 1 == self.total:
                self.last = now
                rate = (event.iteration + 1 - self.first) / max(now - self.start, 1e-9)
                self._say(
                    f"  [{event.iteration + 1:>{len(str(self.total))}}/{self.total}] J {event.J:10.4g}  "
                    f"|grad| {event.grad_norm:9.3g}  regions {event.n_regions_after:3d}  "
                    f"params {len(event.params_after):4d}  {rate:7.1f} it/s"
                )

    def close(self) -> None:
        pass


class DiskProjection:
    """Once the record holds its first 10 iterations, warn (once) if, at that rate, the whole run
    would not fit in the free space of the record's folder: a full disk stops the run cleanly
    (exit 74) and gaps resume continues it, but a researcher would rather know at the start."""

    AFTER = 10

    def __init__(self, recorder: McapRecorder, total: int, command: str) -> None:
        self.recorder, self.total, self.command, self.said = recorder, total, command, False

    def record(self, event) -> None:
        if self.said or not isinstance(event, IterationDone) or event.iteration + 1 < self.AFTER:
            return
        self.said = True
        done = self.recorder.iterations_written
        if not done or self.total <= done:
            return
        need = self.recorder.output.position / done * (self.total - done)
        try:
            free = shutil.disk_usage(self.recorder.path.parent).free
        except OSError:
            return
        if need > free:
            print(f"{self.command}: warning: at the rate of its first {done} iterations the record would need about "
                  f"{need / 1e9:.3g} GB more and {self.recorder.path.parent} has {free / 1e9:.3g} GB free; a full disk "
                  "stops the run cleanly (exit 74) and gaps resume continues it", file=sys.stderr, flush=True)

    def close(self) -> None:
        pass


EXPANSION_STOPS = {
    "no valid split": "stopped: an attempt found no valid split (Algorithm 1, line 10)",
    "max splits": "stopped: --max-splits reached",
    "": "still open at the end",
}


def _summary(result, elapsed: float) -> str:
    c = result.config
    n = len(result.J)
    tail = result.J[-min(10, n):]
    lines = [
        f"done: all {n} iterations in {elapsed:.1f} s",
        f"  batch J (last {len(tail)}): {tail.mean():.5g}   (the mean of the last batches' mean returns)",
    ]
    ev = result.evaluation
    if ev is not None:  # (the names gaps replay info and gaps report give them)
        lines.append(f"  evaluated J ({ev.episodes} episodes, 95% CI): {ev.J:.5g} [{ev.ci95_low:.5g}, {ev.ci95_high:.5g}]"
                     "   (the final policy on fresh episodes)")
    if c.env.startswith("lqr"):
        env = make_env(c.env)
        if c.algo == "gpomdp":
            lines.append(f"  J of the final policy, exact: "
                         f"{_exact(lambda: expected_return(env, result.policy.K, c.sigma, c.horizon, c.gamma))}")
        lines.append(f"  J of the best linear policy, exact: "
                     f"{_exact(lambda: best_linear_policy(env, c.sigma, c.horizon, c.gamma)[1])}")
    lines.append(f"  parameters: {result.policy.n_params}   regions: {result.policy.n_regions}")
    if c.algo == "gaps":
        at = f" at iterations {result.split_iterations}" if result.split_iterations else ""
        lines.append(f"  expansions: {result.n_splits}{at}; expansion {EXPANSION_STOPS[result.expansion_stopped]}")
    return "\n".join(lines)


def _exact(value) -> str:
    try:
        return f"{value():.5g}"
    except NotComputable as e:
        return str(e)


def _resume(args: argparse.Namespace) -> int:
    command_line = ["gaps", *sys.argv[1:]]
    # While the record is copied, SIGTERM and SIGHUP stop at once like Ctrl-C: the copy is removed
    # and the original stays as it was (by default they would kill the process and leave the copy).
    starting = StopRequest()
    starting.phase = "starting"
    try:
        with starting:
            res = prepare_resume(args.run, iterations=args.iterations, out=args.out, force=args.force,
                                 command_line=command_line)
            try:
                res.publish()
            except BaseException:
                res.abandon()  # (the copy is removed; the original stays, or was replaced by a complete copy)
                raise
    except NothingToResume as e:
        if not args.no_rerun:  # the record is complete; its view may not be (a resume killed while rebuilding it)
            _update_view(Path(args.run))
        print(f"gaps resume: {e}")
        return 0
    except (ResumeError, RecordingError, RecordingExists) as e:
        print(f"gaps resume: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.errno in WRITE_ERRNOS:  # a full disk while copying: not a bad argument
            print(f"gaps resume: error: cannot write the continued record {args.out or 'beside ' + args.run}: "
                  f"{e.strerror}; {args.run} is unchanged", file=sys.stderr)
            return WRITE_FAILED
        print(f"gaps resume: error: {e.filename or args.run}: {e.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ngaps resume: interrupted before training continued; {args.run} holds what it held",
              file=sys.stderr)
        return starting.exit_code
    c = res.config
    print(f"gaps resume: {res.path}: continuing {c.algo} on {c.env}, seed {c.seed}, at iteration "
          f"{res.kept_iterations} of {c.iterations}", file=sys.stderr)
    for note in res.notes:
        print(f"  note: {note}", file=sys.stderr)
    printer = ProgressPrinter(quiet=args.quiet, total=c.iterations, first=res.kept_iterations)
    try:
        code = _run_training("gaps resume", c, [res.recorder], printer, res.path, None, start=res.state,
                             completed=res.kept_iterations)
    finally:
        res.release()
    if not args.no_rerun and code != WRITE_FAILED:
        try:
            rrd = to_rerun(res.path, force=True)
        except (OSError, RecordingError) as e:
            print(f"gaps resume: warning: the view was not rebuilt ({getattr(e, 'strerror', None) or e}); "
                  f"rebuild it with gaps replay to-rerun {res.path} --force", file=sys.stderr)
        else:
            print(f"  rerun view (rebuilt from the record): {rrd}")
    return code


def _update_view(mcap: Path) -> None:
    """Rebuild RUN.rrd from the record unless it already shows this record, every iteration of it."""
    rrd = rerun_path_for(mcap)
    try:
        reason = stale_reason(rrd, mcap) if rrd.is_file() else "is missing"
        if not reason:
            return
        to_rerun(mcap, rrd, force=True)
    except (OSError, RecordingError) as e:
        print(f"gaps resume: warning: {rrd} was not brought up to date ({getattr(e, 'strerror', None) or e}); "
              f"rebuild it with gaps replay to-rerun {mcap} --force", file=sys.stderr)
    else:
        print(f"  rerun view: {rrd} {reason}; rebuilt from the record")


def _view(args: argparse.Namespace) -> int:
    if not args.follow:
        with _StopOnSignal():  # SIGTERM/SIGHUP unwind like Ctrl-C: the servers stop, the scratch folder goes
            return view(args.run, web=args.web, web_port=args.port, data_port=args.data_port)
    run = Path(args.run)
    mcap = run if run.suffix == ".mcap" else run.with_suffix(".mcap") if run.suffix == ".rrd" else \
        run.with_name(run.name + ".mcap")
    try:
        viewer = LiveViewer(web=args.web, web_port=args.port, grpc_port=args.grpc_port)
    except ViewError as e:
        hint = "; use --web to serve the web viewer" if not args.web and not has_display() else ""
        print(f"gaps view: error: {e}{hint}", file=sys.stderr)
        return 2
    if viewer.web:
        print(f"gaps view: live view on 127.0.0.1: open {viewer.page}  (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        with _StopOnSignal():
            return follow(mcap, viewer)
    finally:
        viewer.stop()


def _sweep(args: argparse.Namespace) -> int:
    try:
        _refuse_seed(args)
        envs, algos = parse_list(args.env, "env"), parse_list(args.algo, "algo")
        seeds = parse_seeds(args.seeds)
        out = parse_out(args.out)
        specs = plan(envs, algos, seeds, _settings(args), out)
        viewer = None
        if args.live_web:
            try:
                viewer = LiveViewer(web=True)
            except ViewError as e:
                raise SweepError(f"--live-web: {e}") from None
            print(f"gaps sweep: live view of every run on 127.0.0.1: open {viewer.page}", file=sys.stderr, flush=True)
        options = RecordOptions(args.record_batches, args.record_dtype, args.compression, not args.no_rerun,
                                live=viewer.url if viewer is not None else None)
        try:
            result = sweep(specs, out, workers=args.workers, executor=args.executor, ray_address=args.ray_address,
                           options=options, force=args.force, command_line=["gaps", *sys.argv[1:]], quiet=args.quiet)
        except BaseException:
            if viewer is not None:
                viewer.stop()
            raise
    except SweepError as e:
        print(f"gaps sweep: error: {e}", file=sys.stderr)
        return WRITE_FAILED if isinstance(e, SweepWriteError) else 2
    counts = {s: sum(r.status == s for r in result.runs) for s in ("done", "failed", "interrupted", "pending")}
    print(f"gaps sweep: {counts['done']} of {len(result.runs)} runs done"
          + "".join(f", {n} {s}" for s, n in counts.items() if n and s != "done")
          + f" in {result.wall_s:.1f} s; status in {Path(args.out) / SWEEP_FILE}; next: gaps report {args.out}",
          file=sys.stderr)
    for r in result.failed:
        print(f"  failed: {r.spec.path.name}: {r.error}", file=sys.stderr)
    code = 130 if result.interrupted else (1 if result.failed else 0)
    if viewer is not None:
        code = _serve_until_interrupted(viewer, code, "gaps sweep", stopped_by=result.signal)
    return code


def _report(args: argparse.Namespace) -> int:
    try:
        result = report(args.inputs, paper=args.paper, command_line=" ".join(["gaps", *sys.argv[1:]]), out=args.out)
    except ReportError as e:
        print(f"gaps report: error: {shown(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. a file where the figures folder goes, a read-only folder, a full disk
        print(f"gaps report: error: cannot write {shown(e.filename or args.out or args.inputs[0])}: "
              f"{shown(e.strerror or e)}; the report's files are as they were", file=sys.stderr)
        return WRITE_FAILED if e.errno in WRITE_ERRNOS else 2
    for path, why in result.unreadable:
        print(f"gaps report: left out {shown(path)}: {shown(why)}", file=sys.stderr)
    for path, kept in result.duplicates:
        print(f"gaps report: left out {left_out_copy(result, path, kept)}", file=sys.stderr)
    cut = sum(row["cut_runs"] for row in result.rows)
    if cut:
        print(f"gaps report: {cut} run{'s' if cut != 1 else ''} cut short or interrupted {'are' if cut != 1 else 'is'} "
              "left out of the rows' numbers (listed in the report; continue them with gaps resume or the same gaps "
              "sweep)", file=sys.stderr)
    folder = result.folder
    n, rows = len(result.runs), len(result.rows)
    print(f"gaps report: {n} record{'s' if n != 1 else ''}, {rows} row{'s' if rows != 1 else ''}: "
          f"{shown(folder / 'report.md')}, {shown(folder / 'report.csv')}, {shown(folder / 'report.json')}, "
          f"{len(result.figures)} figures in {shown(folder / 'figures')}")
    return 0


def _settings(args: argparse.Namespace) -> dict:
    """The gaps train settings of a sweep's every run, as given (None: each environment's preset)."""
    return {f.name: getattr(args, f.name) for f in fields(Config) if f.name not in ("env", "algo", "seed")}


def _reproduce(args: argparse.Namespace) -> int:
    try:
        _refuse_seed(args)
        envs = parse_list(args.envs, "envs")
        unknown = [e for e in envs if e not in TABLE1_ENVS]
        if unknown:
            raise SweepError(f"--envs: {', '.join(unknown)} not in Table 1{did_you_mean(unknown[0], TABLE1_ENVS)} "
                             f"({', '.join(TABLE1_ENVS)})")
        out = parse_out(args.out)
        settings = _settings(args)
        specs = plan(envs, ["gaps", "gpomdp"], parse_seeds(args.seeds), settings, out)
        changed = [f"--{f.name.replace('_', '-')} {settings[f.name]}" for f in fields(Config)
                   if f.name in settings and settings[f.name] != f.default]
        if changed and not args.quiet:
            print(f"gaps reproduce: note: {' '.join(changed)}: not the paper's settings, so the report's rows are not "
                  "its Table 1 (a smoke run of the pipeline)", file=sys.stderr)
        options = RecordOptions(args.record_batches, args.record_dtype, args.compression, not args.no_rerun)
        result = sweep(specs, out, workers=args.workers, executor=args.executor, ray_address=args.ray_address,
                       options=options, command_line=["gaps", *sys.argv[1:]], quiet=args.quiet)
    except SweepError as e:
        print(f"gaps reproduce: error: {e}", file=sys.stderr)
        return WRITE_FAILED if isinstance(e, SweepWriteError) else 2
    if result.interrupted:
        print(f"gaps reproduce: interrupted; run the same command again to continue ({out / SWEEP_FILE})",
              file=sys.stderr)
        return 130
    for r in result.failed:
        print(f"  failed: {r.spec.path.name}: {r.error}", file=sys.stderr)
    args.inputs, args.out, args.paper = [str(out)], None, True
    code = _report(args)
    return code if not result.failed else 1


def _envs() -> int:
    print(f"{'env':12s} {'dS':>4s} {'dA':>4s} {'iterations':>10s} {'H':>5s} {'gamma':>6s}  {'gpomdp step':>12s}  gaps step")
    for name in ENV_NAMES:
        shown = "lqr1d" if name == "lqr<k>d" else name
        if name in ("lqr1d", "lqr2d"):
            continue
        env, p = make_env(shown, threads=1), env_preset(shown)
        dims = ("k", "k") if name == "lqr<k>d" else (str(env.state_dim), str(env.action_dim))
        print(f"{name:12s} {dims[0]:>4s} {dims[1]:>4s} {p.iterations:10d} {p.horizon:5d} {p.gamma:6g}  "
              f"{'adam ' + format(p.gpomdp_step, 'g'):>12s}  {p.gaps_optimizer} {p.gaps_step:g}")
    print("N = 100 trajectories per iteration for every preset; lqr1d and lqr2d are lqr<k>d with k = 1, 2.")
    return 0


class UsageError(ValueError):
    """A bad command-line value; the message is one line."""


def _recording_path(args, config) -> Path:
    if args.out is None:
        path = default_recording_path(config)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path
    out = args.out
    if out.strip() == "" or out.endswith(("/", os.sep)) or Path(out).name in ("", ".", ".."):
        raise UsageError(f"--out {out!r} is not a file name (give a path such as runs/lqr1d-seed0)")
    path = Path(out)
    path = path if path.suffix == ".mcap" else path.with_name(path.name + ".mcap")
    if not path.parent.is_dir():
        raise UsageError(f"directory {path.parent} does not exist")
    for target in (path, rerun_path_for(path)):
        try:
            check_name(target)
            path_max = os.pathconf(target.parent, "PC_PATH_MAX")
        except OSError:
            raise UsageError(f"--out: the file name {target.name[:40]}... is too long for this file system "
                             f"({len(os.fsencode(target.name))} bytes)") from None
        if len(os.fsencode(os.path.abspath(target))) >= path_max:
            raise UsageError(f"--out: the path is too long for this file system (limit {path_max} bytes)")
    return path


def _close_all(sinks: list) -> tuple[list[str], list[str]]:
    """Close every sink: the one-line problems of the record, and those of the view (which
    `gaps replay to-rerun` can rebuild from the record, so they do not fail the run)."""
    record, view = [], []
    for sink in sinks:
        try:
            sink.close()
        except OSError as e:
            text = str(e) if isinstance(e, (RecordingWriteError, FileExistsError)) else \
                f"cannot write {e.filename or sink.path}: {e.strerror or e}"
            (record if isinstance(sink, McapRecorder) else view).append(text)
    return record, view


def _train(args: argparse.Namespace) -> int:
    values = {f.name: getattr(args, f.name) for f in fields(Config)}
    try:
        config = Config(**values)
        resolved = config.resolved()
        path = None if args.no_record else _recording_path(args, resolved)
    except (ConfigError, UsageError) as e:
        print(f"gaps train: error: {e} (see gaps train --help)", file=sys.stderr)
        return 2
    printer = ProgressPrinter(quiet=args.quiet)
    sinks, rrd_path, viewer, record = [], None, None, None
    command_line = ["gaps", *sys.argv[1:]]
    if path is not None:
        targets = [path] if args.no_rerun else [path, rerun_path_for(path)]
        for target in targets:  # check everything before anything is created or truncated
            if target.is_dir():
                print(f"gaps train: error: {target} is a directory", file=sys.stderr)
                return 2
            if target.exists() and not args.force:
                print(f"gaps train: error: {target} exists; refusing to overwrite it (use --force)", file=sys.stderr)
                return 2
    try:
        if path is not None:
            record = McapRecorder(path, force=args.force, record_dtype=args.record_dtype,
                                  record_batches=args.record_batches, compression=args.compression,
                                  command_line=command_line, fsync=args.fsync)
            sinks.append(record)
        if args.live or args.live_web:
            viewer = LiveViewer(web=args.live_web)
        if (path is not None and not args.no_rerun) or viewer is not None:
            rrd_path = rerun_path_for(path) if path is not None and not args.no_rerun else None
            # background: the .rrd is written by a child process, on the other core; it says which record
            # it shows (the record's recorder comes first, so its identity is known at the run's start)
            sinks.append(RerunRecorder(rrd_path, force=args.force, command_line=command_line, background=True,
                                       record_identity=(lambda: record.identity) if record is not None else None,
                                       live=viewer.url if viewer is not None else None))
    except (OSError, ViewError) as e:  # exists, busy, not permitted, no viewer ...: nothing was created
        for sink in sinks:
            sink.discard()
        if isinstance(e, ViewError):
            hint = "; use --live-web to watch in a browser" if args.live and not has_display() else ""
            print(f"gaps train: error: --live: {e}{hint}", file=sys.stderr)
            return 2
        message = str(e) if isinstance(e, (RecordingExists, RecordingWriteError)) else \
            f"cannot write {e.filename or path}: {e.strerror}"
        print(f"gaps train: error: {message}", file=sys.stderr)
        return WRITE_FAILED if isinstance(e, RecordingWriteError) else 2  # a full disk is not a bad flag
    if path is not None:
        also = f" (view: {rrd_path})" if rrd_path else ""
        print(f"gaps train: recording to {path}{also}", file=sys.stderr)
    if viewer is not None:
        where = f"open {viewer.page}" if viewer.web else "in the Rerun viewer"
        print(f"gaps train: streaming live on 127.0.0.1: {where}", file=sys.stderr, flush=True)
    code = 130
    try:
        code = _run_training("gaps train", config, sinks, printer, path, rrd_path)
    finally:
        if viewer is not None and viewer.web:
            code = _serve_until_interrupted(viewer, code, stopped_by=code - 128 if code > 128 else None)
    return code


def _serve_until_interrupted(viewer, code: int, command: str = "gaps train", stopped_by: int | None = None) -> int:
    """After the run: the web viewer keeps the live view until Ctrl-C. Not after a SIGTERM or
    SIGHUP stopped the run: whoever sent it (a scheduler, `timeout`, a closed terminal) wants the
    process gone, servers and all, not waiting for a Ctrl-C nobody will type."""
    if stopped_by is not None and stopped_by != signal.SIGINT:
        viewer.stop()
        return code
    try:
        with _StopOnSignal():
            print(f"{command}: the live view stays on {viewer.page} (Ctrl-C stops)", file=sys.stderr, flush=True)
            while viewer.running():
                time.sleep(0.5)
    except KeyboardInterrupt:  # (also one that came before the loop began)
        print("", file=sys.stderr)
    finally:
        viewer.stop()
    return code


class _StopOnSignal:
    """SIGTERM and SIGHUP stop like Ctrl-C (the servers are then stopped, not left behind)."""

    def __enter__(self):
        def stop(signum, frame):
            raise KeyboardInterrupt

        self._previous = {sig: signal.signal(sig, stop) for sig in StopRequest.SIGNALS if sig != signal.SIGINT}
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


def _run_training(command: str, config: Config, sinks: list, printer: ProgressPrinter, path: Path | None,
                  rrd_path: Path | None, start: TrainState | None = None, completed: int = 0) -> int:
    """Train (or continue from `start`) into `sinks` and `printer`; a signal stops after the iteration
    (`StopRequest`). The files are closed before anything is printed about them, and what is printed
    comes from them: the iterations a record holds are those its recorder wrote."""
    t0 = time.monotonic()
    mcap = next((s for s in sinks if isinstance(s, McapRecorder)), None)
    stop = StopRequest()
    result, interrupted, diverged, write_error = None, False, None, None
    watch = [DiskProjection(mcap, config.resolved().iterations, command)] if mcap is not None else []
    with stop:
        try:
            result = train(config, stop.guard(Tee(*sinks, *watch, printer, stop)), start=start)
        except TrainingDiverged as e:
            diverged = str(e)
        except RecordingWriteError as e:
            write_error = str(e)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            stop.phase = "closing"  # signals now only wait: the files are being completed
            record_problems, view_problems = _close_all(sinks)
            view_problems += [s.error for s in sinks if isinstance(s, RerunRecorder) and s.error]  # (a child's)
            stop.phase = "finishing"
        write_error = write_error or (record_problems[0] if record_problems else None)
        if write_error:  # one line: the record's problem, and the view's if it has one too
            print(f"{command}: error: {'; '.join([write_error, *view_problems])}", file=sys.stderr)
            return WRITE_FAILED
        for problem in view_problems:
            print(f"{command}: warning: {problem} (the record is complete; rebuild the view with "
                  f"gaps replay to-rerun {path} --force)", file=sys.stderr)
            rrd_path = None
        if diverged:
            print(f"{command}: diverged: {diverged}", file=sys.stderr)
            return 1
        if interrupted:
            if mcap is not None:
                it = mcap.iterations_written
            else:
                it = printer.last_iteration.iteration + 1 if printer.last_iteration else completed
            saved = f"; the recording is complete up to there: {path}" if path else ""
            print(f"\n{command}: interrupted after {it} complete iterations{saved}", file=sys.stderr)
            return stop.exit_code
        try:
            print(_summary(result, time.monotonic() - t0))
        except KeyboardInterrupt:
            return stop.exit_code
    if path is not None:
        print(f"  recording: {path} ({path.stat().st_size / 1e6:.2f} MB)")
    if rrd_path is not None:
        print(f"  rerun view: {rrd_path} ({rrd_path.stat().st_size / 1e6:.2f} MB); open it with: gaps view {rrd_path}")
    return 0


COMMANDS = {"train": _train, "resume": _resume, "sweep": _sweep, "report": _report, "reproduce": _reproduce,
            "envs": lambda args: _envs(),
            "view": lambda args: _view(args),
            "replay": run_command}


def main(argv: list[str] | None = None) -> int:
    name = "gaps"
    try:
        parser = build_parser()
        args, unknown = parser.parse_known_args(argv)
        if unknown:  # reported by the subcommand's parser, so the hint names `gaps train --help` (or the like)
            sub = next((a for a in parser._subparsers._group_actions if isinstance(a, argparse._SubParsersAction)),
                       None)
            chooser = sub.choices.get(args.command) if sub is not None and args.command else parser
            if args.command == "replay" and getattr(args, "replay_command", None):
                replay_sub = next(a for a in chooser._subparsers._group_actions
                                  if isinstance(a, argparse._SubParsersAction))
                chooser = replay_sub.choices[args.replay_command]
            chooser.error(f"unrecognized arguments: {' '.join(unknown)}")
        if args.command is None:
            parser.print_help()
            return 2
        name = f"gaps {args.command}"
        if cpu_dispatch.outcome().get("ignored"):  # a misspelt opt-out must not pass unseen
            print(f"{name}: warning: ignored {cpu_dispatch.outcome()['ignored']} (docs/reproducibility.md)",
                  file=sys.stderr)
        np.seterr(all="ignore")  # non-finite values are detected and reported by train()
        code = COMMANDS[args.command](args)
        sys.stdout.flush()  # here, so that a closed pipe is seen (and handled) now rather than at exit
    except BrokenPipeError:  # e.g. `gaps replay info RUN --json | head`: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 128 + signal.SIGPIPE
    except KeyboardInterrupt:  # outside training (start-up, replay): nothing to finish
        print(f"\n{name}: interrupted", file=sys.stderr)
        code = 130
    if is_gaps_command():  # done, the files complete: a late Ctrl-C must not interrupt the interpreter's exit
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
