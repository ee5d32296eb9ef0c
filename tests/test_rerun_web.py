"""The web viewer in headless Chromium: a run's .rrd, served as `gaps view --web` serves it, is received
and drawn in the default blueprint, and the servers are idle afterwards; live views show the run as it
grows. What the page shows is read with tesseract (the screenshot enlarged 2x). Skipped, with the
reason, where Chromium, node, puppeteer-core or tesseract is missing (`make web-tools` installs the
browser; `apt-get install tesseract-ocr`)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gaps import Config, train
from gaps.events import Tee
from recorders.mcap_recorder import McapRecorder
from recorders.rerun_recorder import RerunRecorder

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
os.environ.setdefault("CI", "1")

import bench_web_view  # noqa: E402

MISSING = bench_web_view.tools_missing()
OCR_MISSING = MISSING or bench_web_view.ocr_missing()
needs_browser = pytest.mark.skipif(bool(MISSING), reason=f"headless browser not available: {MISSING}")
needs_ocr = pytest.mark.skipif(bool(OCR_MISSING), reason=f"cannot read screenshots here: {OCR_MISSING}")

# What the default blueprint shows (panel titles), and what only the viewer's automatic layout shows.
BLUEPRINT_TITLES = ("Return J", "Latest split search")
STATE_TITLES = {1: "Policy now", 2: "Partition now"}  # by the state's dimension
AUTOMATIC = ("state/fill", "policy/bands", "Viewport (Grid")


def blueprint_problems(text: str, state_dim: int = 2) -> list[str]:
    words = " ".join(text.split())
    missing = [t for t in (*BLUEPRINT_TITLES, STATE_TITLES[state_dim]) if t not in words]
    automatic = [t for t in AUTOMATIC if t in words]
    return [f"missing {t!r}" for t in missing] + [f"automatic layout: {t!r}" for t in automatic]


@needs_browser
def test_web_viewer_draws_a_run_and_the_servers_go_idle(tmp_path):
    rrd = tmp_path / "small.rrd"
    train(Config(env="lqr1d", algo="gaps", iterations=30, seed=0), RerunRecorder(rrd, metadata={}))
    png = tmp_path / "shot.png"
    result = bench_web_view.open_in_browser(rrd, png, width=1200, height=800, idle_seconds=3.0)
    assert result["data_received_s"] is not None and result["data_bytes"] == rrd.stat().st_size
    assert result["stable_s"] is not None, result  # the picture settled
    assert png.stat().st_size > 20_000  # a picture, not a blank page
    assert result["viewer_server_cpu_s"] < 0.3 and result["data_server_cpu_s"] < 0.3, result


@needs_ocr
def test_the_default_blueprint_shows_even_when_the_data_comes_late(tmp_path):
    """The file's recording starts before its blueprint: a viewer that draws a frame in between (slow
    network, slow machine) has made its automatic layout by then. The blueprint must replace it: here
    the response stalls for 8 s after its first 2 kB, so frames of the recording are drawn first."""
    mcap, rrd = tmp_path / "l2.mcap", tmp_path / "l2.rrd"
    record = McapRecorder(mcap)
    train(Config(env="lqr2d", algo="gaps", iterations=40, seed=0, max_epoch_iterations=10, expansion_retries=5),
          Tee(record, RerunRecorder(rrd, metadata={}, record_identity=lambda: record.identity)))
    record.close()
    png = tmp_path / "stalled.png"
    bench_web_view.open_in_browser(rrd, png, stall=(2000, 8.0), settle=3.0, idle_seconds=0.5)
    text = bench_web_view.ocr(png)
    assert not blueprint_problems(text), (blueprint_problems(text), text[:2000])


@needs_ocr
@pytest.mark.slow
def test_the_default_blueprint_shows_as_gaps_view_serves_it(tmp_path):
    rrd = tmp_path / "l2.rrd"
    train(Config(env="lqr2d", algo="gaps", iterations=40, seed=0, max_epoch_iterations=10, expansion_retries=5),
          RerunRecorder(rrd, metadata={}))
    png = tmp_path / "plain.png"
    bench_web_view.open_in_browser(rrd, png, settle=3.0, idle_seconds=0.5)
    text = bench_web_view.ocr(png)
    assert not blueprint_problems(text), (blueprint_problems(text), text[:2000])


def cursor(text: str) -> int | None:
    """The iteration in the time panel's field (`#1234`, the right end of the collapsed time panel)."""
    found = [int(m) for m in re.findall(r"#\s?(\d{2,7})\b", text)]
    return max(found) if found else None


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def page_of(process: subprocess.Popen, marker: str, timeout: float = 120) -> str:
    """The viewer URL a gaps command prints on stderr ("... open http://127.0.0.1:...")."""
    deadline, seen = time.monotonic() + timeout, ""
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        seen += line
        if marker in line and "open http" in line:
            return re.search(r"open (http://127\.0\.0\.1:\d+/\S+)", line).group(1)
        if not line and process.poll() is not None:
            break
    raise AssertionError(f"no URL printed: {seen[-2000:]}")


@needs_ocr
@pytest.mark.slow
def test_a_followed_run_shows_a_later_iteration_later(tmp_path):
    """gaps train writes; gaps view --follow --web streams it; one page, two screenshots 20 s apart."""
    gaps = [sys.executable, "-m", "replay.cli"]
    out = tmp_path / "run"
    trainer = subprocess.Popen([*gaps, "train", "--env", "lqr1d", "--algo", "gaps", "--iterations", "300000", "--seed",
                                "0", "--quiet", "--no-rerun", "--out", str(out)], cwd=REPO, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    follower = subprocess.Popen([*gaps, "view", f"{out}.mcap", "--follow", "--web"], cwd=REPO, text=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        page = page_of(follower, "live view")
        first, second = tmp_path / "first.png", tmp_path / "second.png"
        bench_web_view.screenshot_page(page, first, settle=15, again=20, out2=second, live=True)
        a, b = bench_web_view.ocr(first), bench_web_view.ocr(second)
    finally:
        stop(trainer)
        stop(follower)
    assert not blueprint_problems(b, 1), (blueprint_problems(b, 1), b[:2000])
    assert cursor(a) is not None and cursor(b) is not None and cursor(b) > cursor(a), (cursor(a), cursor(b))
