"""Load time of a run's .rrd in the Rerun web viewer (headless Chromium), and the servers' CPU after it.

    .venv/bin/python benchmarks/bench_web_view.py [--iterations 1000] [--rrd RUN.rrd] [--repeats 3]
    .venv/bin/python benchmarks/bench_web_view.py --screenshots docs/   # the docs/rerun.md screenshots

Serves the file exactly as `gaps view --web` does (the `rerun` executable's static web viewer on
127.0.0.1 plus `recorders.rerun_view.serve_rrd` for the file), opens the page in headless
Chromium through benchmarks/web_screenshot.mjs and prints, in seconds since navigation start:
the page's load event, the viewer's canvas shown, the .rrd received, and the view drawn (the
viewer's last non-trivial frame before it went idle), then the CPU time the two servers used in
the 5 s after that. Target (issue 12): a 1000-iteration lqr1d .rrd loaded and drawn within 5 s
of page load, servers idle afterwards.

Needs Debian's `chromium` and npm's `puppeteer-core` (`make web-tools`); without them it says so
and exits 0. Without --rrd it records lqr1d GAPS (seed 0) with `gaps train` first.
"""

from __future__ import annotations

import argparse
import http.server
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")  # the rerun executable sends no usage analytics when CI is set

from recorders.rerun_view import _RrdHandler, _free_port, data_url, serve_rrd, web_command, web_url  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "web_screenshot.mjs"
GAPS = [sys.executable, "-m", "replay.cli"]


def ocr_missing() -> str:
    """Why a screenshot cannot be read here ('' when it can)."""
    if not shutil.which("tesseract"):
        return "no tesseract (apt-get install tesseract-ocr)"
    try:
        import PIL  # noqa: F401, PLC0415 - (installed with matplotlib)
    except ImportError:
        return "no Pillow"
    return ""


def ocr(png: Path) -> str:
    """The text tesseract reads in a screenshot, enlarged 2x first (it reads the viewer's small type then)."""
    from PIL import Image  # noqa: PLC0415

    big = Path(str(png) + ".2x.png")
    with Image.open(png) as im:
        im.resize((im.width * 2, im.height * 2), Image.LANCZOS).save(big)
    try:
        done = subprocess.run(["tesseract", str(big), "-"], capture_output=True, text=True, timeout=300)
    finally:
        big.unlink(missing_ok=True)
    return done.stdout


class _StalledHandler(_RrdHandler):
    """Serves the .rrd as `gaps view` does, pausing after its first `stall_after` bytes (a slow network)."""

    stall_after: int
    stall_seconds: float

    def write_body(self, data: bytes) -> None:
        self.wfile.write(data[:self.stall_after])
        self.wfile.flush()
        time.sleep(self.stall_seconds)
        self.wfile.write(data[self.stall_after:])


def serve_stalled(rrd: Path, port: int, stall_after: int, stall_seconds: float) -> http.server.ThreadingHTTPServer:
    """As `recorders.rerun_view.serve_rrd`, but the response pauses after `stall_after` bytes: the viewer
    then has the recording's start, and draws frames of it, before the rest (the blueprint) arrives."""
    stalled = type("Stalled", (_StalledHandler,), {"stall_after": stall_after, "stall_seconds": stall_seconds})
    return serve_rrd(rrd, port, stalled)


def tools_missing() -> str:
    """Why the browser cannot run here ('' when it can)."""
    if not shutil.which(os.environ.get("CHROMIUM", "chromium")) and not Path(os.environ.get("CHROMIUM", "/usr/bin/chromium")).is_file():
        return "no chromium (apt-get install chromium, or make web-tools)"
    if not shutil.which("node"):
        return "no node"
    found = [p for p in (os.environ.get("PUPPETEER_CORE"), REPO / ".web" / "node_modules" / "puppeteer-core") if p and Path(p).exists()]
    return "" if found else "no puppeteer-core (make web-tools)"


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def screenshot_page(page: str, out_png: Path, *, width: int = 1600, height: int = 1000, settle: float = 5.0,
                    again: float | None = None, out2: Path | None = None, live: bool = False, timeout: float = 180,
                    data: str | None = None, when: int | None = None) -> dict:
    """Headless Chromium on `page` (benchmarks/web_screenshot.mjs); its JSON line."""
    done = subprocess.run(["node", str(SCRIPT), page, str(out_png), "--width", str(width), "--height", str(height),
                           "--timeout", str(timeout), "--settle", str(settle), *(["--data", data] if data else []),
                           *(["--time", str(when)] if when is not None else []),
                           *(["--again", str(again), "--out2", str(out2)] if again is not None else []),
                           *(["--live", "1"] if live else [])],
                          capture_output=True, text=True, timeout=2 * timeout + (again or 0) + 120)
    if done.returncode != 0:
        raise RuntimeError(f"web_screenshot.mjs failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def open_in_browser(rrd: Path, out_png: Path, when: int | None = None, width: int = 1600, height: int = 1000,
                    idle_seconds: float = 5.0, settle: float = 5.0, stall: tuple[int, float] | None = None) -> dict:
    """Serve `rrd` as `gaps view --web` does, open it in headless Chromium, screenshot; timings and server CPU.
    stall: (bytes, seconds): the file's response pauses after its first bytes (`serve_stalled`)."""
    wp, dp = _free_port(0), _free_port(0)
    server = serve_rrd(rrd, dp) if stall is None else serve_stalled(rrd, dp, *stall)
    data = data_url(rrd, dp)
    page = web_url(wp, data)
    viewer = subprocess.Popen(web_command(wp, data), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)  # the static server is up well within this
        result = screenshot_page(page, out_png, width=width, height=height, settle=settle, data=data, when=when)
        # Idle once the data are sent: CPU of both servers over idle_seconds after the page has closed
        # (the page is closed when the script returns, as a browser tab left open would not change it).
        c0, p0 = cpu_seconds(viewer.pid), time.process_time()
        time.sleep(idle_seconds)
        result["viewer_server_cpu_s"] = round(cpu_seconds(viewer.pid) - c0, 3)
        result["data_server_cpu_s"] = round(time.process_time() - p0, 3)
        result["idle_window_s"] = idle_seconds
        return result
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
        server.shutdown()
        server.server_close()


def record(folder: Path, env: str, iterations: int, extra: list[str] = ()) -> Path:
    out = folder / f"{env}-gaps"
    subprocess.run([*GAPS, "train", "--env", env, "--algo", "gaps", "--iterations", str(iterations), "--seed", "0",
                    "--quiet", "--force", "--out", str(out), *extra], check=True, stdout=subprocess.DEVNULL, cwd=REPO)
    return out.with_suffix(".rrd")


def screenshots(folder: Path, target: Path) -> None:
    """The four screenshots of docs/rerun.md: lqr1d and lqr2d GAPS, last iteration and an early one."""
    runs = {"lqr1d": record(folder, "lqr1d", 1000),
            "lqr2d": record(folder, "lqr2d", 1000, ["--max-epoch-iterations", "50", "--expansion-retries", "20"])}
    for env, rrd in runs.items():
        for label, when in (("last", None), ("early", 40)):
            png = target / f"rerun-{env}-{label}.png"
            r = open_in_browser(rrd, png, when, settle=20.0)  # docs pictures: give the viewer time to finish
            print(f"{png}: picture final at {r['stable_s']} s (data received {r['data_received_s']} s; changed "
                  f"later: {r['changed_after_stable']})")


DRAW_RUNS = {"lqr1d": ["--env", "lqr1d"],  # issue 20's two: lqr2d with these is the heaviest default view
             "lqr2d": ["--env", "lqr2d", "--expansion-retries", "100", "--max-epoch-iterations", "50"]}
DRAW_SCRIPT = REPO / "benchmarks" / "web_draw_cost.mjs"


def empty_like(rrd: Path, mcap: Path, out: Path) -> Path:
    """A recording with the same views (the run's start: blueprint, properties) and no data."""
    from recorders.mcap_reader import read_recording  # noqa: PLC0415
    from recorders.rerun_recorder import RerunRecorder  # noqa: PLC0415

    recording = read_recording(mcap)
    recorder = RerunRecorder(out, metadata=recording.metadata, force=True)
    recorder.record(recording.events[0])  # RunStarted
    recorder.close()
    return out


def draw_cost(folder: Path, iterations: int, repeats: int, frames: int) -> None:
    """Per-frame cost of each run's view against an empty recording with the same views, in one browser session."""
    runs = {}
    for name, flags in DRAW_RUNS.items():
        (folder / name).mkdir()
        out = folder / name / "run"
        subprocess.run([*GAPS, "train", "--algo", "gaps", "--iterations", str(iterations), "--seed", "0", "--quiet",
                        "--force", "--out", str(out), *flags], check=True, stdout=subprocess.DEVNULL, cwd=REPO)
        rrd = out.with_suffix(".rrd")
        runs[name] = (empty_like(rrd, out.with_suffix(".mcap"), folder / name / "empty.rrd"), rrd)
    servers, pages = [], {}
    wp = _free_port(0)
    files = [f for pair in runs.values() for f in pair]
    for f in files:
        dp = _free_port(0)
        servers.append(serve_rrd(f, dp))
        pages[f] = web_url(wp, data_url(f, dp))
    viewer = subprocess.Popen(web_command(wp, data_url(files[0], 1)), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        load = os.getloadavg()[0]
        done = subprocess.run(["node", str(DRAW_SCRIPT), "--repeats", str(repeats), "--frames", str(frames),
                               *[pages[f] for f in files]], capture_output=True, text=True, timeout=7200)
        if done.returncode != 0:
            raise RuntimeError(f"web_draw_cost.mjs failed: {done.stderr.strip()[-2000:]}")
        result = json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
        for server in servers:
            server.shutdown()
            server.server_close()
    print(f"draw cost per frame in the web viewer (headless Chromium, SwiftShader, 1600x1000), {iterations} iterations, "
          f"{repeats} alternated repeats in one browser session, {frames} frames each; load {load:.2f} -> "
          f"{os.getloadavg()[0]:.2f} (1-min)")
    for name, (empty, rrd) in runs.items():
        e, r = result["pages"][pages[empty]], result["pages"][pages[rrd]]
        ratios = [a / b for a, b in zip(r["wall_ms"], e["wall_ms"])]
        work = [a / b for a, b in zip(r["work_ms"], e["work_ms"]) if a and b]
        print(f"  {name}: {rrd.stat().st_size / 1e6:.2f} MB; frame wall {statistics.median(r['wall_ms']):.0f} ms vs "
              f"empty {statistics.median(e['wall_ms']):.0f} ms: x{statistics.median(ratios):.2f} (repeats "
              f"{', '.join(f'x{x:.2f}' for x in ratios)}; target <= x1.5); viewer work per frame "
              f"x{statistics.median(work):.2f}" if work else "")
        print(f"    drawn after {statistics.median(r['drawn_s']):.0f} s (empty: {statistics.median(e['drawn_s']):.0f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--rrd", type=Path, help="an existing .rrd (default: record lqr1d GAPS first)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--png", type=Path, help="keep the last screenshot here")
    parser.add_argument("--screenshots", type=Path, metavar="DIR", help="write the docs screenshots into DIR instead")
    parser.add_argument("--draw-cost", action="store_true", help="per-frame draw cost of lqr1d and lqr2d (issue 20's "
                        "settings) against empty recordings with the same views, one browser session")
    parser.add_argument("--frames", type=int, default=40, help="frames measured per page (--draw-cost)")
    args = parser.parse_args()
    missing = tools_missing()
    if missing:
        print(f"skipped: {missing}")
        return
    with tempfile.TemporaryDirectory(prefix="bench-web-") as tmp:
        folder = Path(tmp)
        if args.screenshots:
            screenshots(folder, args.screenshots)
            return
        if args.draw_cost:
            draw_cost(folder, args.iterations, args.repeats, args.frames)
            return
        rrd = args.rrd or record(folder, "lqr1d", args.iterations)
        # The same views with almost no data: what the viewer itself needs to start and draw them.
        (folder / "ref").mkdir()
        reference = record(folder / "ref", "lqr1d", 2)
        print(f"{rrd.name}: {rrd.stat().st_size / 1e6:.2f} MB; reference (2 iterations, same views): "
              f"{reference.stat().st_size / 1e6:.3f} MB; machine load {os.getloadavg()[0]:.2f} (1-min)")
        results = {"run": [], "reference": []}
        for r in range(args.repeats):
            for name, path in (("reference", reference), ("run", rrd)):
                res = open_in_browser(path, args.png or folder / "shot.png")
                results[name].append(res)
                print(f"  {name:9s} {r}: load event {res['load_event_s']} s, viewer canvas {res['canvas_s']} s, .rrd "
                      f"received {res['data_received_s']} s, drawn {res['drawn_s']} s, picture final {res['stable_s']} s "
                      f"(changed later: {res['changed_after_stable']}); then in {res['idle_window_s']:.0f} s: viewer "
                      f"server {res['viewer_server_cpu_s']} s CPU, data server {res['data_server_cpu_s']} s CPU")
        final = {k: [x["stable_s"] - x["load_event_s"] for x in v if x["stable_s"] is not None] for k, v in results.items()}
        if final["run"] and final["reference"]:
            run, ref = statistics.median(final["run"]), statistics.median(final["reference"])
            print(f"median: picture final {run:.2f} s after the page's load event (target <= 5 s: {run / 5:.2f} of it); "
                  f"the 2-iteration reference {ref:.2f} s, so the 1000 iterations' data add {run - ref:+.2f} s "
                  f"(load {os.getloadavg()[0]:.2f})")
        else:
            print("the picture never settled within the timeout")

if __name__ == "__main__":
    main()
