"""docs/results/table1.md's table, from the files `gaps report --paper` writes (reads nothing else):

    .venv/bin/python benchmarks/studies/table1_markdown.py REPORT_DIR [--fill docs/results/table1.md]

table1.csv gives each row (env, algo, variant, seeds, J, its interval, d, splits, the paper's J
and d); report.csv, the same rows in the same order, the paper's interval, the range of d and the
runs cut short. Numbers are shown to 4 significant figures. `--fill DOC` writes, instead of
printing, the table, the report.md's run table (verbatim) and its figure list between DOC's
`<!-- table: begin -->`/`<!-- table: end -->`, `runs` and `figures` markers (the rest of DOC is
left as it is).
"""

from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path


def _g(x: str) -> str:
    return "—" if x == "" else f"{float(x):.4g}"


def _interval(low: str, high: str) -> str:
    return "—" if low == "" else f"[{_g(low)}, {_g(high)}]"


def _fill(doc: Path, folder: Path, table: str) -> None:
    text, md = doc.read_text(), (folder / "report.md").read_text()
    runs = md[md.index("## Runs\n") + len("## Runs\n"):md.index("## Figures")].strip()
    figures = re.findall(r"!\[[^\]]*\]\(figures/[^)]*\)", md[md.index("## Figures"):])
    for name, block in (("table", table), ("runs", f"\n{runs}\n\n"), ("figures", "\n".join(figures) + "\n")):
        marker = re.compile(rf"<!-- {name}: begin -->\n.*?<!-- {name}: end -->", re.S)
        if not marker.search(text):
            raise SystemExit(f"table1_markdown.py: {doc} has no <!-- {name}: begin/end --> markers")
        text = marker.sub(lambda _: f"<!-- {name}: begin -->\n{block}<!-- {name}: end -->", text)
    doc.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report_dir", type=Path)
    parser.add_argument("--fill", type=Path, metavar="DOC", help="fill DOC's generated blocks instead of printing")
    args = parser.parse_args()
    folder = args.report_dir
    lines = []
    with open(folder / "table1.csv", newline="") as f:
        table1 = list(csv.DictReader(f))
    with open(folder / "report.csv", newline="") as f:
        full = list(csv.DictReader(f))
    assert [(r["env"], r["algo"], r["seeds"]) for r in table1] == [(r["env"], r["algo"], r["seeds"]) for r in full]
    lines.append("| env | algo | variant | seeds | J | 95% CI over seeds | d (min-max) | splits | paper J | paper 95% CI "
                 "| paper d |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for t, r in zip(table1, full):
        seeds = t["seeds"] + (f" (+{r['cut_runs']} cut)" if r["cut_runs"] not in ("", "0") else "")
        d = _g(t["params_mean"]) + (f" ({_g(r['params_min'])}-{_g(r['params_max'])})"
                                    if r["params_min"] != r["params_max"] else "")
        lines.append(f"| {t['env']} | {t['algo']} | {t['variant']} | {seeds} | {_g(t['J_mean'])} | "
              f"{_interval(t['J_ci_low'], t['J_ci_high'])} | {d} | {_g(t['splits_mean'])} | {_g(t['paper_J'])} | "
              f"{_interval(r['paper_J_ci_low'], r['paper_J_ci_high'])} | {t['paper_d']} |")
    table = "\n".join(lines) + "\n"
    if args.fill:
        _fill(args.fill, folder, table)
    else:
        print(table, end="")


if __name__ == "__main__":
    main()
