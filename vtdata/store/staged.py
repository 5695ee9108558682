"""A session's full-rate streams staged on disk from pass 1 until its Parquet part is written.

A 30-minute session's streams are ~70 MB of Arrow (360k tactile and 180k joint rows). Held in memory
through pass 2 and publishing, they were most of the difference between a 5- and a 30-minute ingest's
peak memory. Staged as an uncompressed Arrow IPC file (a plain write, no encoding), they are read back
one record batch (= one Parquet row group) at a time when the part is written.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.ipc as ipc


@dataclass(frozen=True)
class StagedTable:
    path: Path
    num_rows: int

    def batches(self) -> Iterator[pa.RecordBatch]:
        """The staged record batches in order; read, not memory-mapped, so one is resident at a time."""
        with pa.OSFile(str(self.path)) as fh:
            reader = ipc.open_file(fh)
            for i in range(reader.num_record_batches):
                yield reader.get_batch(i)


def stage_table(table: pa.Table, path: Path, batch_rows: int) -> StagedTable:
    """Write ``table`` to ``path`` in record batches of at most ``batch_rows`` rows."""
    with pa.OSFile(str(path), "wb") as sink, ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table, max_chunksize=batch_rows)
    return StagedTable(Path(path), table.num_rows)


def record_batches(table: pa.Table | StagedTable, batch_rows: int) -> Iterator[pa.RecordBatch]:
    """A table's rows as record batches of at most ``batch_rows`` rows, staged or in memory alike."""
    if isinstance(table, StagedTable):
        yield from table.batches()
    else:
        yield from table.to_batches(max_chunksize=batch_rows)
