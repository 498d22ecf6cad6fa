"""A run directory and its store: what a run leaves behind, written as it goes.

    format.py   the names (store.zarr, meta.json, summary.json), the layout's constants,
                StoreError and the small helpers both sides use
    writer.py   RunLogWriter: every record into store.zarr, chunk by chunk; the chunk being
                filled flushed to its tail file at least once a second
    tail.py     a chunk's tail file (TAIL_FORMAT): frames with their length and a CRC-32
    reader.py   open_run / RunReader: arrays whole, in blocks of rows, or as records, the
                tail of a store not closed included
    legacy.py   older runs' log.msgpack, converted by ``python -m zflock.store RUN_DIR``

``store.zarr`` is a Zarr format 2 group, one array per quantity with named dimensions, so
``xarray.open_zarr(RUN_DIR / "store.zarr")`` gives one Dataset; a run killed at any moment
leaves a store whose every round up to the last flush is read back.  The layout, the
chunking and the crash-safety rules: docs/design.md, "The store".

    run = open_run("runs/<id>")                 # RunReader
    q = run.array("q")                          # (K, n, p), whole
    for block in run.iter_blocks(["q", "qd0"]): # the same in chunks of rows
        ...
"""
from zflock.store.format import (
    BLOCK_BYTES, BLOSC, CHUNK_ROWS_MAX, CHUNK_ROWS_MIN, CHUNK_TARGET_BYTES, FLUSH_BYTES, FLUSH_S,
    LEGACY_LOG_NAME, META_NAME, STORE_FORMAT, STORE_NAME, SUMMARY_NAME, StoreError,
    adjacency_to_neighbours, chunk_rows_for, neighbours_to_adjacency,
)
from zflock.store.tail import TAIL_FORMAT, tail_name
from zflock.store.writer import RunLogWriter
from zflock.store.reader import (
    RunReader, StoredArray, iter_records, open_run, read_meta, read_records, stack_records,
)
from zflock.store.legacy import convert_legacy, iter_legacy_records, main

__all__ = [
    "BLOCK_BYTES",
    "BLOSC",
    "CHUNK_ROWS_MAX",
    "CHUNK_ROWS_MIN",
    "CHUNK_TARGET_BYTES",
    "FLUSH_BYTES",
    "FLUSH_S",
    "LEGACY_LOG_NAME",
    "META_NAME",
    "STORE_FORMAT",
    "STORE_NAME",
    "SUMMARY_NAME",
    "StoreError",
    "adjacency_to_neighbours",
    "chunk_rows_for",
    "neighbours_to_adjacency",
    "TAIL_FORMAT",
    "tail_name",
    "RunLogWriter",
    "RunReader",
    "StoredArray",
    "iter_records",
    "open_run",
    "read_meta",
    "read_records",
    "stack_records",
    "convert_legacy",
    "iter_legacy_records",
    "main",
]
