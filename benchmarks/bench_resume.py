"""Resume start-up: read a record cut short, copy its prefix, rebuild the state, re-check the tail.

    .venv/bin/python benchmarks/bench_resume.py [--skip-swimmer]

Targets (issue: exact resume): 1000-iteration lqr1d record <= 0.5 s; 100-iteration Swimmer
record (N=100, H=200, the preset) <= 2 s. The records are cut by dropping their summary and
footer (what a kill -9 after the last iteration leaves), so the start-up reads the file front to
back as it would after a crash. Making the Swimmer record takes a few minutes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from gaps import Config, train
from recorders.mcap_recorder import McapRecorder
from replay.resume import prepare_resume


def cut_record(config: Config, path: Path) -> Path:
    rec = McapRecorder(path, command_line=["bench"])
    train(config, rec)
    rec.close()
    cut = path.with_name("cut-" + path.name)
    cut.write_bytes(path.read_bytes()[:_data_end(path)])
    return cut


def _data_end(path: Path) -> int:
    """Where the last chunk's message indexes end (the start of the data-end record)."""
    with open(path, "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    last = max(indexes, key=lambda c: c.chunk_start_offset)
    return last.chunk_start_offset + last.chunk_length + last.message_index_length


def startup(cut: Path, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        work = cut.with_name("work-" + cut.name)
        work.write_bytes(cut.read_bytes())
        t0 = time.perf_counter()
        res = prepare_resume(work)
        times.append(time.perf_counter() - t0)
        res.abandon()
        work.unlink()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-swimmer", action="store_true")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f} (2 cores)")
    with tempfile.TemporaryDirectory() as folder:
        cases = [("lqr1d GAPS, 1000 iterations", Config(env="lqr1d", algo="gaps", iterations=1000), 0.5, 5)]
        if not args.skip_swimmer:
            cases.append(("swimmer GAPS, 100 iterations", Config(env="swimmer", algo="gaps", iterations=100), 2.0, 3))
        for name, config, target, repeats in cases:
            cut = cut_record(config, Path(folder) / f"{config.env}.mcap")
            times = startup(cut, repeats)
            med = statistics.median(times)
            print(f"resume start-up, {name} ({cut.stat().st_size / 1e6:.1f} MB): median {med:.3f} s of {repeats} "
                  f"(min {min(times):.3f}); target {target} s -> {med / target:.2f} of the target")


if __name__ == "__main__":
    main()
