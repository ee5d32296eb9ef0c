"""docs/results/table1.md's table, from the files `gaps report --paper` writes (reads nothing else):

    .venv/bin/python benchmarks/studies/table1_markdown.py REPORT_DIR [--fill docs/results/table1.md]

table1.csv gives each row (env, algo, variant, seeds, J, its interval, d, splits, the paper's J
and d); report.csv, the same rows in the same order, the paper's interval, the range of d and the
runs cut short. Numbers are shown to 4 significant figures. `--fill DOC` writes, instead of
printing, the table, the report.md's run table (verbatim) and its figure list between DOC's
`<!-- table: begin -->`/`<!-- table: end -->`, `runs` and `figures` markers (each once; the rest
of DOC is kept byte for byte, and DOC is replaced by renaming, never written through a link; bad
input is one line and DOC is left as it was).
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import sys
from pathlib import Path

from recorders.output import OutputFile


class Failed(Exception):
    """Bad input; the message is one line for the user."""


def _g(x: str) -> str:
    return "—" if x == "" else f"{float(x):.4g}"


def _interval(low: str, high: str) -> str:
    return "—" if low == "" else f"[{_g(low)}, {_g(high)}]"


def _fill(doc: Path, folder: Path, table: str) -> None:
    """DOC's generated blocks replaced, every other byte of it kept; the new DOC is renamed over
    the old one (a link is refused, never written through; on any error DOC is as it was)."""
    if doc.is_symlink():
        raise Failed(f"{doc} is a symbolic link (to {os.readlink(doc)}); give the file itself")
    text, md = _read(doc), _read(folder / "report.md")
    runs_at, figures_at = md.find("\n## Runs\n"), md.find("\n## Figures\n")  # (headings: a line of their own)
    if not 0 <= runs_at < figures_at:
        raise Failed(f"{folder / 'report.md'} has no Runs and Figures sections: not a gaps report --paper")
    runs = md[runs_at + len("\n## Runs\n"):figures_at].strip()
    figures = re.findall(r"!\[[^\]]*\]\(figures/[^)]*\)", md[figures_at:])
    for name, block in (("table", table), ("runs", f"\n{runs}\n\n"), ("figures", "\n".join(figures) + "\n")):
        begin, end = f"<!-- {name}: begin -->", f"<!-- {name}: end -->"
        at = [m.end() for m in re.finditer(re.escape(begin) + r"\r?\n", text)]  # (a CRLF line is a line too)
        if len(at) != 1 or text.count(begin) != 1 or text.count(end) != 1 or at[0] > text.index(end):
            raise Failed(f"{doc} needs one '{begin}' line and, after it, one '{end}'")
        text = text[:at[0]] + block + text[text.index(end):]
    out = OutputFile.replace(doc)
    try:
        out.write(text.encode())
        out.publish()
    finally:
        out.close()


def _read(path: Path) -> str:
    """The file's text exactly (no newline translation: a CRLF line stays one)."""
    try:
        return path.read_bytes().decode()
    except UnicodeDecodeError as e:
        raise Failed(f"{path} is not UTF-8 text (byte {e.start})") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report_dir", type=Path)
    parser.add_argument("--fill", type=Path, metavar="DOC", help="fill DOC's generated blocks instead of printing")
    args = parser.parse_args()
    try:
        table = _table(args.report_dir)
        if args.fill:
            _fill(args.fill, args.report_dir, table)
        else:
            print(table, end="")
    except (Failed, OSError) as e:
        what = f"{e.filename}: {e.strerror}" if isinstance(e, OSError) and e.filename else e
        sys.exit(f"table1_markdown.py: error: {what}; nothing was written")


def _table(folder: Path) -> str:
    lines = []
    with open(folder / "table1.csv", newline="") as f:
        table1 = list(csv.DictReader(f))
    with open(folder / "report.csv", newline="") as f:
        full = list(csv.DictReader(f))
    if [(r.get("env"), r.get("algo"), r.get("seeds")) for r in table1] != [(r.get("env"), r.get("algo"), r.get("seeds"))
                                                                           for r in full]:
        raise Failed(f"{folder}: table1.csv and report.csv are not of one report (their rows differ)")
    lines.append("| env | algo | variant | seeds | J | 95% CI over seeds | d (min-max) | splits | paper J | paper 95% CI "
                 "| paper d |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    try:
        for t, r in zip(table1, full):
            seeds = t["seeds"] + (f" (J of {t['J_seeds']})" if t.get("J_seeds", t["seeds"]) != t["seeds"] else "")
            seeds += f" (+{r['cut_runs']} cut)" if r["cut_runs"] not in ("", "0") else ""
            d = _g(t["params_mean"]) + (f" ({_g(r['params_min'])}-{_g(r['params_max'])})"
                                        if r["params_min"] != r["params_max"] else "")
            lines.append(f"| {t['env']} | {t['algo']} | {t['variant']} | {seeds} | {_g(t['J_mean'])} | "
                  f"{_interval(t['J_ci_low'], t['J_ci_high'])} | {d} | {_g(t['splits_mean'])} | {_g(t['paper_J'])} | "
                  f"{_interval(r['paper_J_ci_low'], r['paper_J_ci_high'])} | {t['paper_d'] or '—'} |")
    except (KeyError, ValueError) as e:
        raise Failed(f"{folder}: table1.csv or report.csv is not from gaps report --paper ({type(e).__name__}: "
                     f"{e})") from None
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
