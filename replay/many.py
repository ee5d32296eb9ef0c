"""Many recorded runs at once: which records a list of files and folders names, what tells runs
of one (env, algo) apart, and one tidy table of all their iterations.

    import replay
    table = replay.scalars(["runs/", "other/b.mcap"])       # one row per (run, iteration)
    table.groupby(["env", "algo", "settings", "iteration"]).J.mean()
    for run in replay.open_many("runs/"):                    # one open run at a time
        print(run.path, run.batch_J(), run.evaluation)

A folder stands for every `*.mcap` under it, but hidden files and folders (a sweep's size probe,
`.estimate-ENV-ALGO.mcap`); a file is taken as named. `settings` is the label `gaps report`
gives a row: the settings that differ between the runs of one (env, algo), e.g.
`iterations=40, sigma=2`, empty when they all agree.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import asdict
from pathlib import Path

from gaps.config import unused_settings

from .run import RUN_COLUMNS, SERIES_COLUMNS, Run, open_run, require

# What decides a run's training but its seed: `threads` cannot change results, `eval_episodes`
# only how precisely its final policy is measured. Runs that differ only there are one variant.
NOT_SETTINGS = ("seed", "threads", "eval_episodes")


class NoRecords(ValueError):
    """An input names nothing to read; the message is one line."""


def as_inputs(inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """One path or many, as a list of Paths (a str is one path, not an iterable of characters)."""
    if isinstance(inputs, (str, os.PathLike)):
        return [Path(inputs)]
    return [Path(p) for p in inputs]


def find_records(inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """The records that `inputs` (files and folders, in any mix) name: each folder's `*.mcap`
    (sorted; hidden ones left out), each file as given; a file named twice (also through its
    folder) once. Raises NoRecords for an input that does not exist."""
    found: list[Path] = []
    seen: set[Path] = set()
    for given in as_inputs(inputs):
        if given.is_dir():
            paths = [p for p in sorted(given.rglob("*.mcap"))
                     if not any(part.startswith(".") for part in p.relative_to(given).parts)]
        elif given.exists():
            paths = [given]
        else:
            raise NoRecords(f"{given} does not exist")
        for p in paths:
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                found.append(p)
    return found


def display_root(inputs: list[Path]) -> Path:
    """The folder that records are shown relative to: the one folder given, else the folder
    that holds every input."""
    if len(inputs) == 1 and inputs[0].is_dir():
        return inputs[0]
    parents = [os.path.abspath(p if p.is_dir() else p.parent) for p in inputs]
    return Path(os.path.commonpath(parents)) if parents else Path(".")


def display_name(path: str | os.PathLike, root: Path) -> str:
    """`path` relative to `root` (a record in a subfolder keeps its folder: backup/x.mcap)."""
    relative = os.path.relpath(os.path.abspath(path), os.path.abspath(root))
    return str(path) if relative.startswith("..") else relative


def shown_value(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def settings_labels(configs: list[dict]) -> list[str]:
    """For each config (`asdict(Config)`: every setting), the settings in which runs of its (env, algo)
    differ, as `name=value, ...` (sorted by name; empty when they all agree)."""
    settings = [_settings(c) for c in configs]
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for s in settings:
        groups[(s.get("env"), s.get("algo"))].append(s)
    differ = {key: sorted(k for k in set().union(*group) if any(v.get(k) != group[0].get(k) for v in group))
              for key, group in groups.items()}
    return [", ".join(f"{k}={shown_value(s.get(k))}" for k in differ[(s.get("env"), s.get("algo"))])
            for s in settings]


def settings_key(config: dict) -> str:
    """Runs with equal keys are the same experiment (seeds apart)."""
    return json.dumps(_settings(config), sort_keys=True)


def _settings(config: dict) -> dict:
    """(A GPOMDP run's GAPS-only settings change no bit of it: not its settings, as in `gaps report`.)"""
    ignored = {*NOT_SETTINGS, *unused_settings(config.get("algo"))}
    return {k: v for k, v in config.items() if k not in ignored}


def open_many(inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Run]:
    """Every record `inputs` names, opened one at a time: each run is closed when the next one is
    opened (thousands of records never hold thousands of files open), so keep what you read from
    it, not the Run. A record that cannot be read raises RecordingError naming it."""
    for path in find_records(inputs):
        with open_run(path) as run:
            yield run


def scalars(inputs: str | os.PathLike | Iterable[str | os.PathLike], config: Iterable[str] = ()):
    """One tidy pandas DataFrame of every iteration of every record `inputs` names: `run` (the
    record's path), `env`, `algo`, `seed`, `settings` (see the module doc), then a column per
    setting named in `config` (e.g. `config=["sigma"]`; `config_step_size` for the setting
    `step_size`, whose name the per-iteration column has), then `Run.scalars()`'s columns.
    Needs pandas (the [analysis] extra)."""
    pd = require("pandas", "replay.scalars()")
    asked = list(dict.fromkeys(config))  # (each once; env, algo and seed are columns already)
    frames, configs = [], []
    for run in open_many(inputs):
        c = asdict(run.config)
        unknown = [name for name in asked if name not in c]
        if unknown:
            raise ValueError(f"config: no setting {unknown[0]!r}; settings: {', '.join(sorted(c))}")
        frames.append(run.scalars())
        configs.append(c)
    if not frames:
        given = as_inputs(inputs)
        raise NoRecords(f"no record (*.mcap) in {', '.join(str(p) for p in given)}" if given else
                        "no records given: pass record files (.mcap) and folders of records")
    added = [name for name in asked if name not in RUN_COLUMNS]
    for frame, c, label in zip(frames, configs, settings_labels(configs)):
        frame.insert(4, "settings", label)
        for i, name in enumerate(added):
            frame.insert(5 + i, f"config_{name}" if name in SERIES_COLUMNS else name, c[name])
    return pd.concat(frames, ignore_index=True)
