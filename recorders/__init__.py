"""MCAP and Rerun sinks for training events (see issue: train-and-record)."""

import gaps  # noqa: F401, E402 - before numpy loads: pins its CPU-dependent kernels (gaps.cpu_dispatch)
