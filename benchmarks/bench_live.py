"""What watching a run live costs the run: training time per iteration with a viewer attached.

    .venv/bin/python benchmarks/bench_live.py [--iterations 20000] [--repeats 3] [--env lqr1d]

Side by side in one script run, alternated: `gaps train --env lqr1d --algo gaps --iterations N` as a
user runs it (MCAP + .rrd), and the same with `--live-web` and a headless Chromium page open on the
printed URL for the whole run (the page is opened as soon as the URL is printed). The time per
iteration comes from the record (`/run/wall_clock`: its elapsed time at every iteration): the median
of per-iteration differences over the second half of the run, when the page is attached and
drawing. Target (issue 20): live streaming slows training by at most 5% per iteration. lqr1d is the
worst case: its iterations take about a millisecond, so the stream carries a thousand iterations a
second; a MuJoCo iteration takes a second or more.

Needs Chromium and puppeteer-core (`make web-tools`); without them it says so and exits 0.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_web_view import tools_missing  # noqa: E402
from recorders.mcap_reader import read_recording  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
GAPS = [sys.executable, "-m", "replay.cli"]
PAGE = re.compile(r"open (http://127\.0\.0\.1:\d+/\S+)")


def per_iteration(mcap: Path) -> float:
    """Median wall time between consecutive iterations over the second half of the run (seconds)."""
    clock = [(it, elapsed) for event, it, _, elapsed in read_recording(mcap).wall_clock if event == "iteration"]
    half = clock[len(clock) // 2:]
    return statistics.median(b[1] - a[1] for a, b in zip(half, half[1:]))


def run(folder: Path, name: str, iterations: int, env: str, live: bool) -> tuple[float, float, dict]:
    out = folder / name
    command = [*GAPS, "train", "--env", env, "--algo", "gaps", "--iterations", str(iterations), "--seed", "0", "--quiet",
               "--force", "--out", str(out), *(["--live-web"] if live else [])]
    t0 = time.perf_counter()
    trainer = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    browser, info = None, {}
    try:
        for line in trainer.stderr:
            found = PAGE.search(line)
            if live and found and browser is None:  # the page, open for the whole run
                browser = subprocess.Popen(["node", str(REPO / "benchmarks" / "web_screenshot.mjs"), found.group(1),
                                            str(folder / f"{name}.png"), "--live", "1", "--settle", "1",
                                            "--again", "100000", "--out2", str(folder / f"{name}-2.png")],
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            if "the live view stays on" in line:
                info["viewer_alive_at_end"] = browser is not None and browser.poll() is None
                trainer.send_signal(signal.SIGINT)  # done: stop serving
        trainer.wait(timeout=600)
    finally:
        if browser is not None:  # node ends the Chromium it started (its own process group) on SIGTERM
            browser.terminate()
            browser.wait(timeout=60)
        if trainer.poll() is None:
            trainer.kill()
            trainer.wait()
    return per_iteration(out.with_suffix(".mcap")), time.perf_counter() - t0, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--env", default="lqr1d")
    args = parser.parse_args()
    missing = tools_missing()
    if missing:
        print(f"skipped: {missing}")
        return
    plain, live = [], []
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        folder = Path(tmp)
        print(f"gaps train --env {args.env} --algo gaps --iterations {args.iterations}, alternated, "
              f"load {os.getloadavg()[0]:.2f} (1-min) at the start", flush=True)
        for r in range(args.repeats):
            p, wall_p, _ = run(folder, f"plain{r}", args.iterations, args.env, live=False)
            q, wall_q, info = run(folder, f"live{r}", args.iterations, args.env, live=True)
            plain.append(p)
            live.append(q)
            print(f"  round {r}: per iteration {p * 1e3:.3f} ms without, {q * 1e3:.3f} ms with --live-web and a page "
                  f"open (x{q / p:.3f}); whole runs {wall_p:.1f} s / {wall_q:.1f} s; page still open at the end: "
                  f"{info.get('viewer_alive_at_end')}; load {os.getloadavg()[0]:.2f}", flush=True)
    ratio = statistics.median(b / a for a, b in zip(plain, live))
    print(f"median: {statistics.median(plain) * 1e3:.3f} ms vs {statistics.median(live) * 1e3:.3f} ms per iteration: "
          f"live x{ratio:.3f} (target <= x1.05); load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
