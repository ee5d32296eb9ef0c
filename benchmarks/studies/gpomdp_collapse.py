"""Why GPOMDP's linear policy collapses on HalfCheetah/Ant: measured from the records alone.

    .venv/bin/python benchmarks/studies/gpomdp_collapse.py [--every 50] RECORD.mcap [...]

For every record (a GPOMDP run on a MuJoCo task), at every `--every`-th iteration and at the
best batch J, one line of what the policy and its batch looked like:

* `J`: the batch-mean discounted return;
* `|K|max`, `|K|F`: the largest entry and the Frobenius norm of the gain matrix K (a = K s + noise);
* `clip`: the share of drawn actions outside the action box [-1, 1] (the environment clips them);
* `mean out`: the share of *mean* actions K s outside the box: where a mean is outside by more
  than sigma, at least 84% of its draws (Phi(1)) clip to the same edge, so the return carries
  little signal about K there while the score (a - K s) s / sigma^2 still adds its full variance
  to the gradient (just outside the edge about half the draws still land inside);
* `|dKs|`: how far one update moved the mean action, mean over the batch's states of
  |(K_{k+1} - K_k) s| (Euclidean in action space): the effective step in what the policy does;
* `flip` (HalfCheetah): the share of trajectories whose torso pitch |obs[1]| exceeds pi/2 at
  some step (the cheetah on its back); (Ant) the share that terminated (unhealthy) before H;
* `|s|max`: the largest |state| component of the batch (the states are not scaled);
* at the end: the mean discounted return of the flipped (Ant: terminated) trajectories against
  the others of the same batches (the same policy).

`--summary`: one markdown table row per record instead (medians over every `--every`-th
iteration, the last batch's |K|F and clipped share, the flipped share over those batches and
the mean return of flipped / upright trajectories).

Needs records with their batches (`--record-batches all`; float32 is enough). Reads only them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gaps  # noqa: F401 - before numpy: pins its CPU-dependent kernels (gaps.cpu_dispatch)
import numpy as np

import replay


def measure(run, k: int, shape: tuple[int, int]) -> dict:
    """The figures of iteration k (batch k and the update after it); shape: K's (dA, dS)."""
    batch = run.batch(k)
    if batch is None:
        raise SystemExit(f"{run.path.name}: iteration {k} has no batch (record made without --record-batches all)")
    K = run.params_at(k).reshape(shape)
    K_next = run.params_at(k + 1).reshape(K.shape)
    states = np.asarray(batch.states[:, :-1], dtype=float)  # states[:, t]: where action t was taken
    alive = np.asarray(batch.alive, dtype=bool)
    s = states[alive]
    actions = np.asarray(batch.actions, dtype=float)[alive]
    mean = s @ K.T
    out = {
        "iteration": k, "J": float(run.iteration(k).J),
        "K_max": float(np.abs(K).max()), "K_fro": float(np.linalg.norm(K)),
        "clip": float(np.mean(np.abs(actions) > 1.0)), "mean_out": float(np.mean(np.abs(mean) > 1.0)),
        "dKs": float(np.mean(np.linalg.norm(s @ (K_next - K).T, axis=1))),
        "s_max": float(np.abs(s).max()),
    }
    if run.config.env == "halfcheetah":
        pitch = np.abs(np.asarray(batch.states, dtype=float)[:, :, 1])
        flipped = (pitch > np.pi / 2).any(axis=1)
    elif run.config.env == "ant":
        flipped = ~alive[:, -1]
    else:
        flipped = np.zeros(len(alive), dtype=bool)
    out["flip"] = float(np.mean(flipped))
    returns = batch.returns(run.config.gamma)
    out["returns_flipped"], out["returns_upright"] = returns[flipped], returns[~flipped]
    return out


def gain_shape(run) -> tuple[int, int]:
    """(dA, dS) of the linear policy's K, from the recorded policy."""
    return run.policy_at(0).K.shape


def describe(path: Path, every: int) -> list[str]:
    with replay.open(path) as run:
        c = run.config
        J = run.series()["J"]
        n = run.n_iterations
        best = int(np.argmax(J))
        head = (f"{path}: {c.env} {c.algo}, sigma {c.sigma:.4g}, {c.optimizer} {c.step_size:g}, N {c.batch}, "
                f"{n}/{c.iterations} iterations; batch J best {J[best]:.4g} at {best}, last-10 {J[-10:].mean():.4g}"
                + (f", evaluation {run.evaluation.J:.4g}" if run.evaluation else ""))
        lines = [head, "  iteration      J  |K|max   |K|F  clip  mean out  |dKs|   flip  |s|max"]
        shape = gain_shape(run)
        ks = sorted({*range(0, n, every), best, n - 1})  # (after the last update: the final policy)
        measured = []
        for k in ks:
            m = measure(run, k, shape)
            measured.append(m)
            lines.append(f"  {k:9d}{' *' if k == best else '  '}{m['J']:7.1f} {m['K_max']:6.2f} {m['K_fro']:6.2f} "
                         f"{m['clip']:5.0%} {m['mean_out']:8.0%} {m['dKs']:6.3f} {m.get('flip', float('nan')):6.0%} "
                         f"{m['s_max']:7.1f}")
        # the same policy's trajectories, those that flipped (or, Ant, terminated) against the others
        flipped = np.concatenate([m["returns_flipped"] for m in measured])
        upright = np.concatenate([m["returns_upright"] for m in measured])
        if len(flipped):
            lines.append(f"  over these iterations' batches: {len(flipped) / (len(flipped) + len(upright)):.0%} of "
                         f"trajectories flipped (Ant: terminated), mean return {flipped.mean():.4g} against "
                         f"{upright.mean():.4g} for the others of the same batches")
        return lines


def summary(path: Path, every: int) -> str:
    """One table row per record: its settings, the final and best J, and the medians over every
    `every`-th iteration of the per-update move |dKs|, with the last batch's figures."""
    with replay.open(path) as run:
        c = run.config
        J = run.series()["J"]
        n = run.n_iterations
        shape = gain_shape(run)
        measured = [measure(run, k, shape) for k in range(0, n, every)]
        last = measure(run, n - 1, shape)
        flipped = np.concatenate([m["returns_flipped"] for m in measured])
        upright = np.concatenate([m["returns_upright"] for m in measured])
        best = int(np.argmax(J))
        ev = run.evaluation.J if run.evaluation else float("nan")
        return (f"| {path.parent.name}/{path.name} | {c.sigma:.3g} | {c.optimizer} {c.step_size:g} | {ev:.1f} | "
                f"{J[best]:.1f} ({best}) | {J[-10:].mean():.1f} | {np.median([m['dKs'] for m in measured]):.3f} | "
                f"{last['K_fro']:.2f} | {last['clip']:.0%} | {len(flipped) / (len(flipped) + len(upright)):.0%} | "
                f"{flipped.mean() if len(flipped) else float('nan'):.1f} / {upright.mean():.1f} |")


SUMMARY_HEAD = ("| record | sigma | step | final J | best batch J (iteration) | last-10 J | median |dKs| | "
                "final |K|F | clipped (last batch) | flipped | J flipped / upright |\n|---|---|---|---|---|---|---|---|---|---|---|")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("records", nargs="+", type=Path)
    parser.add_argument("--every", type=int, default=50, help="iterations between lines (default: 50)")
    parser.add_argument("--summary", action="store_true", help="one markdown table row per record instead")
    args = parser.parse_args()
    if args.summary:
        print(SUMMARY_HEAD, flush=True)
    for path in args.records:
        print(summary(path, args.every) if args.summary else "\n".join(describe(path, args.every)), flush=True)


if __name__ == "__main__":
    main()
