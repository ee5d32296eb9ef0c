"""How much did the exact-zero fix (issue 11, part 1) change on Minigolf?

    .venv/bin/python benchmarks/studies/exact_zeros.py [--seeds 0-8] [--iterations 100]

Trains short Minigolf GAPS runs (preset, attempts forced every 10 iterations, retries) with
the current convention (centred baseline, rounding-bound zero rule), then re-decides every
recorded search under the convention of records before issue 11 (plain weighted-mean
baseline, exactly-zero rule) on the same stored batch and candidates, and counts the
candidates whose number of usable angles differs (spurious angles of exactly zero side
gradients), the candidates whose validity flips, the searches whose outcome (a valid candidate
or none) differs, and those where both found one but chose another threshold (in 1-D the
selection statistic ||g_l|| + ||g_r|| has near-ties that the baselines' last bits decide).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import gaps  # noqa: E402, F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np  # noqa: E402

import replay  # noqa: E402
from gaps import Config, train  # noqa: E402
from gaps.gpomdp import estimate_gradient  # noqa: E402
from gaps.split_search import evaluate_thresholds  # noqa: E402
from recorders.mcap_recorder import McapRecorder  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-8")
    parser.add_argument("--iterations", type=int, default=100)
    args = parser.parse_args()
    a, b = (int(x) for x in args.seeds.split("-"))
    totals = dict(searches=0, candidates=0, angle_counts_differ=0, spurious_angles=0, validity_flips=0,
                  found_differs=0, chosen_threshold_differs=0)
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(a, b + 1):
            path = Path(tmp) / f"minigolf-{seed}.mcap"
            config = Config(env="minigolf", algo="gaps", iterations=args.iterations, max_epoch_iterations=10,
                            expansion_retries=1000, seed=seed, eval_episodes=0)
            rec = McapRecorder(path, command_line=["benchmarks/studies/exact_zeros.py"])
            train(config, rec)
            rec.close()
            run = replay.open(path)
            p = run.started.params_per_region
            row = dict.fromkeys(totals, 0)
            for s in run.searches:
                redone = run.recompute(s.iteration)
                batch = redone.iteration.batch
                scores = redone.policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
                grad = estimate_gradient(scores, batch.rewards, batch.alive, run.config.gamma, baseline_form="weighted-mean")
                old = evaluate_thresholds(batch, grad, s.result.region, p, s.result.axis, s.result.thresholds,
                                          replace(s.settings, zero_rule="exact", baseline_form="weighted-mean"),
                                          s.result.candidate_steps)
                new = s.result
                row["searches"] += 1
                row["candidates"] += len(new.thresholds)
                differ = old.test.n_angles != new.test.n_angles
                row["angle_counts_differ"] += int(differ.sum())
                row["spurious_angles"] += int((old.test.n_angles - new.test.n_angles).sum())
                row["validity_flips"] += int((old.test.valid != new.test.valid).sum())
                row["found_differs"] += int(old.found != new.found)
                row["chosen_threshold_differs"] += int(old.found and new.found and old.threshold != new.threshold)
            run.close()
            print(f"seed {seed}: " + ", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
            for k in totals:
                totals[k] += row[k]
    print("total: " + ", ".join(f"{k} {v}" for k, v in totals.items()))


if __name__ == "__main__":
    main()
