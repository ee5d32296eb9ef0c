"""The size of a record in each --record-batches mode, from one record: its events written again.

    .venv/bin/python benchmarks/record_batches_sizes.py RUN.mcap

Feeds the events of RUN.mcap (made with --record-batches all) to the MCAP recorder once per mode
(`all`, `searches`, `none`), into a temporary folder beside it, and prints the sizes. The same
events give the same messages, so this is the size the run would have had in each mode.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from recorders.mcap_reader import read_recording
from recorders.mcap_recorder import RECORD_BATCHES, McapRecorder


def main() -> None:
    source = Path(sys.argv[1])
    recording = read_recording(source)
    print(f"{source}: {len(recording.iterations)} iterations, {source.stat().st_size / 1e6:.1f} MB as recorded")
    with tempfile.TemporaryDirectory(dir=source.parent) as folder:
        for mode in RECORD_BATCHES:
            path = Path(folder) / f"{mode}.mcap"
            rec = McapRecorder(path, record_batches=mode, command_line=["record_batches_sizes"])
            for event in recording.events:
                rec.record(event)
            rec.close()
            print(f"  --record-batches {mode:8s}: {path.stat().st_size / 1e6:9.1f} MB")
            path.unlink()


if __name__ == "__main__":
    main()
