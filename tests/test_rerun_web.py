"""The web viewer in headless Chromium: a small run's .rrd, served as `gaps view --web` serves it,
is received and drawn, and the servers are idle afterwards. Skipped (with the reason) where
Chromium, node or puppeteer-core is missing (`make web-tools` installs them)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from gaps import Config, train
from recorders.rerun_recorder import RerunRecorder

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
os.environ.setdefault("CI", "1")

import bench_web_view  # noqa: E402

MISSING = bench_web_view.tools_missing()


@pytest.mark.skipif(bool(MISSING), reason=f"headless browser not available: {MISSING}")
def test_web_viewer_draws_a_run_and_the_servers_go_idle(tmp_path):
    rrd = tmp_path / "small.rrd"
    train(Config(env="lqr1d", algo="gaps", iterations=30, seed=0), RerunRecorder(rrd, metadata={}))
    png = tmp_path / "shot.png"
    result = bench_web_view.open_in_browser(rrd, png, width=1200, height=800, idle_seconds=3.0)
    assert result["data_received_s"] is not None and result["data_bytes"] == rrd.stat().st_size
    assert result["stable_s"] is not None, result  # the picture settled
    assert png.stat().st_size > 20_000  # a picture, not a blank page
    assert result["viewer_server_cpu_s"] < 0.3 and result["data_server_cpu_s"] < 0.3, result
