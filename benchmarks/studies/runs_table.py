"""The figure of docs/experiments.md, "One table of many runs": GAPS on lqr1d with the paper's
split test against the pooled inner-product test, 5 seeds each, from one tidy table of their
records (`replay.scalars`). Make the records first (about 30 s on 2 cores):

    gaps sweep --env lqr1d --algo gaps --seeds 5 --no-rerun --out runs/angles
    gaps sweep --env lqr1d --algo gaps --seeds 5 --no-rerun --split-test inner-product --split-window 10 --out runs/pooled
    python benchmarks/studies/runs_table.py runs/angles runs/pooled --out docs/experiments/runs-table-lqr1d.png
"""

from __future__ import annotations

import argparse

import gaps  # noqa: F401 - first: pins numpy's CPU paths, as the gaps command does
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import replay  # noqa: E402
from gaps.envs import make_env  # noqa: E402
from gaps.lqr_exact import best_linear_policy  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("inputs", nargs="+", help="records and folders of records")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--smooth", type=int, default=20, help="iterations in the rolling mean of J (default: 20)")
    args = parser.parse_args()

    table = replay.scalars(args.inputs, config=["split_test", "sigma", "horizon", "gamma"])
    print(table.groupby(["env", "algo", "settings"]).agg(runs=("run", "nunique"), rows=("iteration", "size")))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, constrained_layout=True)
    for (test, settings), runs in table.groupby(["split_test", "settings"]):
        per_iteration = runs.groupby("iteration").agg(J=("J", "mean"), regions=("regions", "mean"))
        seeds = runs.seed.nunique()
        line, = top.plot(per_iteration.index, per_iteration.J.rolling(args.smooth, min_periods=1).mean(), lw=1.5,
                         label=f"{settings} ({seeds} seeds)")
        for _, run in runs.groupby("run"):  # each seed's number of regions, and their mean
            bottom.step(run.iteration, run.regions, where="post", color=line.get_color(), lw=0.6, alpha=0.35)
        bottom.plot(per_iteration.index, per_iteration.regions, color=line.get_color(), lw=1.5, label=test)
    first = table.iloc[0]
    if first.env.startswith("lqr"):
        _, best = best_linear_policy(make_env(first.env), first.sigma, int(first.horizon), first.gamma)
        top.axhline(best, color="k", lw=0.9, ls="--", label=f"exact best linear J* = {best:.4g}")
    top.set_ylabel(f"batch J, mean over seeds\n(rolling mean of {args.smooth} iterations)")
    top.set_title(f"{first.env} {first.algo}: {table.run.nunique()} runs from replay.scalars(...), one tidy table",
                  fontsize=9)
    top.legend(fontsize=8, loc="lower right")
    bottom.set_ylabel("regions of the policy\n(thin: each seed; thick: mean)")
    bottom.set_xlabel("iteration")
    bottom.legend(fontsize=8, loc="upper left")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
