"""docs/results/table1.md's table, from the files `gaps report --paper` writes (reads nothing else):

    .venv/bin/python benchmarks/studies/table1_markdown.py REPORT_DIR

table1.csv gives each row (env, algo, variant, seeds, J, its interval, d, splits, the paper's J
and d); report.csv, the same rows in the same order, the paper's interval, the range of d and the
runs cut short. Numbers are shown to 4 significant figures.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def _g(x: str) -> str:
    return "—" if x == "" else f"{float(x):.4g}"


def _interval(low: str, high: str) -> str:
    return "—" if low == "" else f"[{_g(low)}, {_g(high)}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report_dir", type=Path)
    folder = parser.parse_args().report_dir
    with open(folder / "table1.csv", newline="") as f:
        table1 = list(csv.DictReader(f))
    with open(folder / "report.csv", newline="") as f:
        full = list(csv.DictReader(f))
    assert [(r["env"], r["algo"], r["seeds"]) for r in table1] == [(r["env"], r["algo"], r["seeds"]) for r in full]
    print("| env | algo | variant | seeds | J | 95% CI over seeds | d (min-max) | splits | paper J | paper 95% CI "
          "| paper d |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for t, r in zip(table1, full):
        seeds = t["seeds"] + (f" (+{r['cut_runs']} cut)" if r["cut_runs"] not in ("", "0") else "")
        d = _g(t["params_mean"]) + (f" ({_g(r['params_min'])}-{_g(r['params_max'])})"
                                    if r["params_min"] != r["params_max"] else "")
        print(f"| {t['env']} | {t['algo']} | {t['variant']} | {seeds} | {_g(t['J_mean'])} | "
              f"{_interval(t['J_ci_low'], t['J_ci_high'])} | {d} | {_g(t['splits_mean'])} | {_g(t['paper_J'])} | "
              f"{_interval(r['paper_J_ci_low'], r['paper_J_ci_high'])} | {t['paper_d']} |")


if __name__ == "__main__":
    main()
