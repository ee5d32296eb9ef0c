"""Cost of the MCAP record per iteration, by chunk compression, on realistic batch sizes.

    .venv/bin/python benchmarks/bench_record.py [--iterations 30]

Two batch shapes: a real lqr1d GAPS run (N=100, H=10), and MuJoCo-Ant-sized synthetic
iterations (N=100, H=200, dS=27, dA=8, 16 regions) whose states are smooth random walks, as
simulator states are, in float64 and as float32-origin data (--record-dtype float32).
Prints write time per iteration, read time per iteration and bytes per iteration for zstd,
lz4 and no compression. Anchor (REFERENCE.md): zstd saves ~4% on full-precision float64 and
~45% on float32-origin data; 200 Ant-size iterations wrote in ~1.1 s uncompressed, ~4 s zstd.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

from gaps import Config, ListRecorder, train
from gaps.events import IterationDone, RunFinished
from gaps.rollout import Batch
from recorders.mcap_reader import read_recording
from recorders.mcap_recorder import COMPRESSIONS, McapRecorder


def ant_sized_events(template_start, iterations: int, rng) -> list:
    n, h, ds, da, m = 100, 200, 27, 8, 16
    events = [template_start]
    for k in range(iterations):
        states = np.cumsum(0.05 * rng.standard_normal((n, h + 1, ds)), axis=1)
        batch = Batch(states, np.clip(rng.standard_normal((n, h, da)), -1, 1), rng.standard_normal((n, h)),
                      np.ones((n, h), bool), rng.integers(0, m, (n, h)))
        d = m * da
        events.append(IterationDone(
            iteration=k, epoch=0, seed_spawn_key=(k, 0), batch=batch, grad_mean=rng.standard_normal(d),
            grad_per_trajectory=rng.standard_normal((n, d)), baseline=rng.standard_normal((h, d)),
            params_before=rng.standard_normal(d), grad_applied=rng.standard_normal(d), params_after=rng.standard_normal(d),
            optimizer_state={"m": rng.standard_normal(d), "v": rng.random(d), "t": np.array(k + 1)},
            J=float(k), J_stderr=1.0, grad_norm=1.0, convergence_statistic=np.nan, n_regions_before=m,
            n_regions_after=m, step_size=0.01,
        ))
    return events


def measure(events, compression: str, record_dtype: str, folder: str) -> tuple[float, float, float]:
    path = os.path.join(folder, f"{compression}-{record_dtype}.mcap")
    if os.path.exists(path):
        os.remove(path)
    its = sum(isinstance(e, IterationDone) for e in events)
    t0 = time.perf_counter()
    rec = McapRecorder(path, compression=compression, record_dtype=record_dtype, command_line=["bench"])
    for e in events:
        rec.record(e)
    rec.close()
    write = (time.perf_counter() - t0) / its
    t0 = time.perf_counter()
    read_recording(path)
    read = (time.perf_counter() - t0) / its
    return write, read, os.path.getsize(path) / its


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=30)
    args = parser.parse_args()
    lqr = ListRecorder()
    t0 = time.perf_counter()
    train(Config(env="lqr1d", algo="gaps", iterations=args.iterations, seed=0), lqr)
    train_per_it = (time.perf_counter() - t0) / args.iterations
    lqr_events = [e for e in lqr.events if not isinstance(e, RunFinished)]
    ant = ant_sized_events(lqr_events[0], args.iterations, np.random.default_rng(np.random.SeedSequence(0)))
    with tempfile.TemporaryDirectory() as folder:
        print(f"lqr1d GAPS training alone: {train_per_it * 1e3:.2f} ms per iteration")
        print(f"{'batch':28s} {'dtype':8s} {'compression':12s} {'write/it':>10s} {'read/it':>10s} {'bytes/it':>11s} {'vs none':>8s}")
        for name, events, dtypes in (("lqr1d N=100 H=10", lqr_events, ("float64",)),
                                     ("Ant-size N=100 H=200 dS=27", ant, ("float64", "float32"))):
            for dtype in dtypes:
                sizes = {}
                for comp in ("none", "lz4", "zstd"):
                    assert comp in COMPRESSIONS
                    w, r, size = measure(events, comp, dtype, folder)
                    sizes[comp] = size
                    print(f"{name:28s} {dtype:8s} {comp:12s} {w * 1e3:8.2f} ms {r * 1e3:8.2f} ms {size:11.0f} "
                          f"{size / sizes['none']:7.0%}")


if __name__ == "__main__":
    main()
