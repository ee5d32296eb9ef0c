"""The run configuration: one typed dataclass that is also the command line.

Fields left as None are filled from the environment's preset (`Config.resolved`), so the
recorded config is always fully explicit. Each field's help text is what `gaps train --help`
shows.
"""

from __future__ import annotations

import math
import typing
from dataclasses import asdict, dataclass, field, fields, replace

from .envs import UnknownEnvironment, did_you_mean, env_preset, make_env, preset_table
from .gpomdp import BASELINES, ESTIMATORS
from .optim import OPTIMIZERS, STEP_SCHEDULES
from .split_test import CORRECTIONS, SPLIT_TESTS

ALGORITHMS = ("gaps", "gpomdp")
AXIS_ORDERS = ("round-robin", "shuffle")


MEMORY_BUDGET = 16 * 2**30  # the machines this is built for have 24 GiB

# The largest value of each integer setting that every place it goes can hold: the record's
# protobuf fields (recorders/schema.py), numpy's int64 and the Rerun view's properties. Checked
# by `validate`, so that nothing is written for a run that could not be recorded to its end.
_UINT32, _INT63 = 2**32 - 1, 2**63 - 1
LIMITS: dict[str, tuple[int, str]] = {
    "iterations": (_UINT32 - 1, "region counts are recorded as uint32 and grow by at most one per iteration"),
    "batch": (_UINT32, "trajectory indices are recorded as uint32 counts"),
    "horizon": (_UINT32, "time steps are recorded as uint32 counts"),
    "candidates": (_UINT32, "recorded as uint32 (SplitSearch.candidates_setting)"),
    "min_angles": (_UINT32, "recorded as uint32 (SplitSearch.min_angles)"),
    "max_splits": (_INT63, "compared with numpy int64 counts"),
    "split_window": (_UINT32, "pooled iterations are recorded as a count"),
    "expansion_retries": (_INT63, "compared with numpy int64 counts"),
    "convergence_window": (_UINT32, "a window longer than any run"),
    "max_epoch_iterations": (_INT63, "compared with numpy int64 counts"),
    "seed": (_INT63, "recorded as uint64 (RunStarted.seed) and shown as int64 by the Rerun view"),
    "threads": (1024, "a thread pool larger than any machine's cores only adds overhead"),
    "eval_episodes": (10_000_000, "as gaps replay evaluate: its standard error is then below 0.03% of the "
                      "returns' spread"),
}
MAX_EVAL_EPISODES = LIMITS["eval_episodes"][0]
MAX_SIGMA = 1e150  # sigma^2 (the policy's variance, and J's noise terms) must stay finite in float64
# Settings that cannot change what a run computes (only how fast): `gaps replay diff` reports them apart.
RESULT_NEUTRAL = ("threads",)
# Settings only GAPS reads (its split searches, convergence test and expansion): a GPOMDP run computes
# the same bits whatever they are (tests/test_report_variants.py checks each), so a report does not
# make a GPOMDP row of its own for them.
GAPS_ONLY = ("alpha", "candidates", "min_angles", "split_test", "split_correction", "split_window", "split_ess_floor",
             "max_splits", "expansion_retries", "axis_order", "convergence_window", "convergence_threshold",
             "max_epoch_iterations")


def unused_settings(algo: str) -> tuple[str, ...]:
    """The settings a run of `algo` does not read (GPOMDP: GAPS_ONLY): not its settings in a report."""
    return GAPS_ONLY if algo == "gpomdp" else ()
# Settings added after records of format 1 were first written, with the value that does what those
# records did: a record holds them only when they differ from it (so a run at these values writes
# exactly the bytes it wrote before), and a reader fills them in.
RECORDED_WHEN_CHANGED = {"split_window": 1, "split_ess_floor": 0.5}


class ConfigError(ValueError):
    """An invalid setting; the message is one line meant for the user."""


def _opt(default, help: str, choices=None):
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass(frozen=True)
class Config:
    env: str = _opt("lqr1d", "environment: lqr1d, lqr2d, lqr<k>d (any k), two-state, minigolf, swimmer "
                    "(Swimmer-v4), halfcheetah (HalfCheetah-v4), ant (Ant-v4). Presets (paper, appendix C; "
                    f"N = 100): {preset_table()} (default: lqr1d)")
    algo: str = _opt("gaps", "algorithm: gaps (piecewise-constant policy, adaptive partition) or "
                     "gpomdp (linear Gaussian policy, fixed space)", ALGORITHMS)
    iterations: int | None = _opt(None, "number of policy-gradient iterations, one batch each; default: the preset")
    batch: int = _opt(100, "trajectories per iteration (N)")
    horizon: int | None = _opt(None, "steps per trajectory (H); default: the environment's preset")
    gamma: float | None = _opt(None, "discount factor; default: the environment's preset")
    sigma: float = _opt(math.sqrt(0.1), "standard deviation of the Gaussian policy noise; the default "
                        "is sigma^2 = 0.1 as in the paper's text (its public code used sigma = 0.1)")
    estimator: str = _opt("gpomdp", "gradient estimator (eq. 2)", ESTIMATORS)
    baseline: str = _opt("optimal", "baseline: optimal per-step, per-component (eq. 39) or none", BASELINES)
    optimizer: str | None = _opt(None, "adam or constant step; default: the environment's preset for gaps, "
                                 "adam for gpomdp (as in the paper's appendix C)", OPTIMIZERS)
    step_size: float | None = _opt(None, "step size eta (Adam's learning rate); default: the preset")
    step_schedule: str = _opt("constant", "step size over iterations k: constant, or inverse-sqrt "
                              "(eta / sqrt(k + 1))", STEP_SCHEDULES)
    adam_beta1: float = _opt(0.9, "Adam first-moment decay")
    adam_beta2: float = _opt(0.999, "Adam second-moment decay")
    adam_eps: float = _opt(1e-8, "Adam epsilon")
    alpha: float = _opt(0.05, "significance level of the split test (Rayleigh test and the "
                        "100(1-alpha) percent confidence interval of the mean angle)")
    candidates: int = _opt(50, "split-point candidates sampled per split search")
    min_angles: int = _opt(10, "minimum trajectories visiting both sides of a candidate for it to be tested "
                           "(inner-product: minimum trajectories with a non-zero gradient on each side)")
    split_test: str = _opt("angles", "split test deciding which candidates are valid: angles (Appendix B, the "
                           "paper's: von Mises interval of the per-trajectory angles inside (pi/2, pi]) or "
                           "inner-product (one-sided test of <E g_left, E g_right> < 0 by the unbiased "
                           "U-statistic and its jackknife variance; see docs/algorithm.md)", SPLIT_TESTS)
    split_correction: str = _opt("none", "multiple-testing control over the candidates of one search: none, "
                                 "holm (family-wise error) or bh (Benjamini-Hochberg false discovery rate)",
                                 CORRECTIONS)
    split_window: int = _opt(1, "batches a split search pools: the last K batches of the convergence window "
                             "(drawn since the last expansion attempt, so all of this epoch), each trajectory "
                             "importance-weighted to the searching policy; 1 is the paper's single batch. Fewer "
                             "when the window is shorter or the weights fall below --split-ess-floor (see "
                             "docs/algorithm.md)")
    split_ess_floor: float = _opt(0.5, "a pooled search uses the longest window whose importance weights have an "
                                  "effective sample size >= this fraction of its trajectories (at worst the "
                                  "searching iteration's own batch)")
    max_splits: int | None = _opt(None, "maximum number of expansions (default: unlimited)")
    expansion_retries: int = _opt(0, "failed expansion attempts tolerated before expansion stops for good; "
                                  "0 is Algorithm 1 (stop at the first attempt where no region has a valid "
                                  "split). After a failure the convergence window restarts, so a retry uses "
                                  "fresh batches")
    axis_order: str = _opt("round-robin", "split axis order: round-robin (epoch e tries axis e mod dS "
                           "first, then the others) or shuffle (a random order per search)", AXIS_ORDERS)
    convergence_window: int = _opt(10, "iterations W of the convergence test; also the minimum epoch length")
    convergence_threshold: float = _opt(1.0, "converged when |mean gradient over W iterations|^2 <= "
                                        "threshold x its noise variance (see gaps.convergence)")
    max_epoch_iterations: int | None = _opt(None, "attempt an expansion after this many iterations of an "
                                            "epoch even if not converged (default: never)")
    eval_episodes: int | None = _opt(None, "fresh episodes of the final policy's evaluation at the end of the run "
                                     "(recorded on /run/evaluation; 0: none); default: the preset (10000 for LQR "
                                     "and Minigolf, 200 for the MuJoCo tasks)")
    seed: int = _opt(0, "seed of the run's numpy SeedSequence")
    threads: int = _opt(0, "simulation threads of the MuJoCo tasks (swimmer, halfcheetah, ant); 0 means all "
                        "cores. Results do not depend on it: the batched engine is bit-identical at any "
                        "thread count")

    def resolved(self) -> "Config":
        """A copy with every None filled from the environment preset; validates first."""
        self.validate()
        preset = env_preset(self.env)
        if self.algo == "gaps":
            optimizer, step = preset.gaps_optimizer, preset.gaps_step
        else:
            optimizer, step = "adam", preset.gpomdp_step
        return replace(
            self,
            iterations=preset.iterations if self.iterations is None else self.iterations,
            horizon=preset.horizon if self.horizon is None else self.horizon,
            gamma=preset.gamma if self.gamma is None else self.gamma,
            optimizer=optimizer if self.optimizer is None else self.optimizer,
            step_size=step if self.step_size is None else self.step_size,
            eval_episodes=preset.eval_episodes if self.eval_episodes is None else self.eval_episodes,
        )

    def validate(self) -> None:
        """Raise ConfigError with one readable line for the first invalid setting."""
        self._check_types()
        try:
            env = make_env(self.env)
        except UnknownEnvironment as e:
            raise ConfigError(str(e)) from None
        for f in fields(self):
            choices = f.metadata.get("choices")
            value = getattr(self, f.name)
            if choices and value is not None and value not in choices:
                raise ConfigError(f"{f.name} must be one of {', '.join(choices)}; got {value!r}"
                                  f"{did_you_mean(str(value), choices)}")
        checks = [
            (self.iterations is None or self.iterations >= 1, f"iterations must be >= 1; got {self.iterations}"),
            (self.batch >= 2, f"batch (N) must be >= 2; got {self.batch}"),
            (self.horizon is None or self.horizon >= 1, f"horizon (H) must be >= 1; got {self.horizon}"),
            (self.gamma is None or 0 < self.gamma <= 1, f"gamma must be in (0, 1]; got {self.gamma}"),
            (self.sigma > 0 and math.isfinite(self.sigma), f"sigma must be > 0; got {self.sigma}"),
            (self.sigma <= MAX_SIGMA, f"sigma must be <= {MAX_SIGMA:g} (its square must be a finite float64); "
             f"got {self.sigma}"),
            (self.step_size is None or (self.step_size > 0 and math.isfinite(self.step_size)),
             f"step size must be > 0; got {self.step_size}"),
            (0 <= self.adam_beta1 < 1 and 0 <= self.adam_beta2 < 1, "Adam betas must be in [0, 1)"),
            (self.adam_eps > 0, f"adam_eps must be > 0; got {self.adam_eps}"),
            (0 < self.alpha < 1, f"alpha must be in (0, 1); got {self.alpha}"),
            (self.candidates >= 1, f"candidates must be >= 1; got {self.candidates}"),
            (self.min_angles >= 2, f"min_angles must be >= 2; got {self.min_angles}"),
            (self.split_window >= 1, f"split_window must be >= 1 (1: the paper's single batch); got {self.split_window}"),
            (0 < self.split_ess_floor <= 1, f"split_ess_floor must be in (0, 1]; got {self.split_ess_floor}"),
            (self.max_splits is None or self.max_splits >= 0, f"max_splits must be >= 0; got {self.max_splits}"),
            (self.expansion_retries >= 0, f"expansion_retries must be >= 0; got {self.expansion_retries}"),
            (self.convergence_window >= 2, f"convergence_window must be >= 2; got {self.convergence_window}"),
            (self.convergence_threshold > 0, f"convergence_threshold must be > 0; got {self.convergence_threshold}"),
            (self.max_epoch_iterations is None or self.max_epoch_iterations >= 1,
             f"max_epoch_iterations must be >= 1; got {self.max_epoch_iterations}"),
            (self.eval_episodes is None or self.eval_episodes >= 0,
             f"eval_episodes must be >= 0 (0: no final evaluation); got {self.eval_episodes}"),
            (self.seed >= 0, f"seed must be >= 0; got {self.seed}"),
            (self.threads >= 0, f"threads must be >= 0 (0: all cores); got {self.threads}"),
            (not (env.discrete_actions and self.algo == "gpomdp"),
             f"{self.env} has discrete actions; the linear Gaussian policy of gpomdp needs continuous ones (use --algo gaps)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        for name, (limit, why) in LIMITS.items():
            value = getattr(self, name)
            if value is not None and value > limit:
                raise ConfigError(f"{name} must be <= {limit} ({why}); got {value}")
        self._check_resources(env)

    def _check_types(self) -> None:
        hints = typing.get_type_hints(Config)
        for f in fields(self):
            value, hint = getattr(self, f.name), hints[f.name]
            allowed = tuple(a for a in typing.get_args(hint)) or (hint,)
            if value is None and type(None) in allowed:
                continue
            if float in allowed and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not any(isinstance(value, t) and not (t is int and isinstance(value, bool)) for t in allowed if t is not type(None)):
                names = " or ".join("None" if t is type(None) else t.__name__ for t in allowed)
                raise ConfigError(f"{f.name} must be {names}; got {getattr(self, f.name)!r}")
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{f.name} must be finite; got {value}")

    def _check_resources(self, env) -> None:
        """Refuse settings whose per-iteration arrays could not fit in memory (bytes, rough)."""
        horizon = self.horizon or env_preset(self.env).horizon
        steps = self.batch * (horizon + 1)
        per_step = env.state_dim + env.action_dim * (env.state_dim + 2)  # states, actions, scores, terms
        window = self.split_window if self.algo == "gaps" else 1  # a pooled search holds the window's batches
        candidates = self.candidates if self.algo == "gaps" else 0  # (GPOMDP makes no split search)
        needed = (8 * 8 * steps * per_step * window
                  + 8 * 6 * candidates * self.batch * window * max(env.action_dim, 1))
        engine = getattr(env, "memory_estimate", None)  # the MuJoCo tasks' simulation state
        if engine is not None:
            needed += engine(self.batch)
        if needed > MEMORY_BUDGET:
            raise ConfigError(
                f"batch {self.batch} x horizon {horizon}{f' x candidates {candidates}' if candidates else ''}"
                f"{f' x split window {window}' if window > 1 else ''} on {self.env} needs about "
                f"{needed / 2**30:.0f} GiB per iteration (limit {MEMORY_BUDGET / 2**30:.0f} GiB)"
            )

    def to_dict(self) -> dict:
        """Every setting, as recorded (`config_json`): those of RECORDED_WHEN_CHANGED only when changed."""
        d = asdict(self)
        for name, value in RECORDED_WHEN_CHANGED.items():
            if d[name] == value:
                del d[name]
        return d

    @staticmethod
    def from_dict(d: dict) -> "Config":
        known = {f.name for f in fields(Config)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown config fields: {', '.join(sorted(unknown))}")
        return Config(**d)
