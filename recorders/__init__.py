"""MCAP and Rerun sinks for training events (see issue: train-and-record)."""
