"""The run directory and its store: what a run leaves behind, written as it goes.

    RUN_DIR/
      scenario.toml   the resolved scenario (file + overrides) every process ran
      meta.json       run id, mode, scenario name and digest, overrides, sizes, true θ
      store.zarr/     the run's numbers, one array per quantity, written in chunks as the run
                      goes (a Zarr format 2 group: zarr-python, xarray, Dask, MATLAB's and
                      Julia's Zarr readers open it; layout below)
      summary.json    the run's figures of merit (orchestrator/run/runner.py)
      *.png           figures
      logs/           each child process's stdout and stderr (distributed runs)

``store.zarr`` (K = rounds logged; with ``log_every`` = m > 1 only rounds k ≡ 0 mod m are):

    k (K,) int64, t (K,) float64 [s]           the round and t_k of each row
    q, qd (K, n, p)                            true follower states at t_k
    q0, qd0, qdd0 (K, p)                       leader state at t_k
    adjacency (K, n, n+1) bool                 a_ij(t_k) as measured (column 0 = leader):
                                               the record's neighbour lists, losslessly
    u, v, v_dot, s (K, n, p)                   every follower's answer at t_k
    theta_hat (K, n, pθ), alpha (K, n, n+1), beta (K, n)
    <key> (K, ...)                             any other fixed-shape array (or number) a
                                               record carries, e.g. fault counts, as it is
    final/                                     the final record (k = rounds, the state at the
                                               end of the horizon): k, t, q, qd, q0, qd0, qdd0,
                                               adjacency, one row each; absent if the run
                                               did not reach its end

Every array's dimensions are named (``_ARRAY_DIMENSIONS``: round, follower, coord, param,
agent), so ``xarray.open_zarr(RUN_DIR / "store.zarr")`` gives one Dataset.  The group's
attributes say ``complete`` (the writer closed the store), ``rounds`` (K), ``log_every``.

Chunks: ``chunk_rows`` rounds per chunk (about 4 MiB of the widest array, a power of two,
64..4096), Blosc (LZ4, byte shuffle) over the chunk stored in Fortran order, so that each
chunk holds every coordinate's time series contiguously: smooth series and constant ones
(α_ij while a_ij = 0, adjacency) compress well (``benchmarks/store_formats.py``).

Crash safety: the writer keeps at most one chunk of rows in memory.  A chunk that is full
is written once, straight to its files (no metadata names its rows yet), then the
consolidated metadata (``.zmetadata``: to a temporary name renamed over the old one)
naming its rows.  Before a chunk is full, at least every ``flush_s`` seconds, and as soon
as ``FLUSH_BYTES`` of them wait, the rows that came since the last flush are appended to
the chunk's tail file ``.tail.<chunk>`` (``TAIL_FORMAT``: frames with their length and a
CRC-32), which goes once the chunk is in chunk files.  A flush therefore
rewrites no file: on ext4 a rename over an existing file or a truncation forces the new
data out at once (``auto_da_alloc``), ≈ 0.2 ms of CPU a file, and a flush used to do that
for every array's chunk and metadata (``benchmarks/README.md, "Phase C"``).  Every array's
``.zarray`` and the group's ``.zattrs`` are written when the store is created and when it
is closed; readers in between use the consolidated metadata, as zarr-python 3 and xarray
do by default.  A run killed at any moment leaves a store whose metadata names only rows
in chunk files, and a tail file cut at worst inside its last frame: ``open_run`` reads
every round up to the last flush (chunk files, then the tail's whole frames), with no
repair step; other Zarr tools read the rounds of the complete chunks.  (Renames and
appends are safe against a killed process, not against a power cut: no fsync.)

Reading (``open_run``: our own chunk reader with numcodecs, see ``StoredArray``)::

    run = open_run("runs/<id>")                 # RunReader
    run.quantities()                            # ['k', 't', 'q', ...]
    q = run.array("q")                          # (K, n, p), whole
    for block in run.iter_blocks(["q", "qd0"]): # the same in chunks of rows
        ...
    run.final, run.meta, run.summary, run.rounds, run.complete

or with the users' own tools: ``zarr.open_group(path, mode="r")``, ``xarray.open_zarr(path)``.
"""
from zflock.store.format import (  # noqa: F401  (the store's public names, one import path)
    BLOCK_BYTES, BLOSC, CHUNK_ROWS_MAX, CHUNK_ROWS_MIN, CHUNK_TARGET_BYTES, FLUSH_BYTES, FLUSH_S,
    LEGACY_LOG_NAME, META_NAME, STORE_FORMAT, STORE_NAME, SUMMARY_NAME, StoreError,
    adjacency_to_neighbours, chunk_rows_for, neighbours_to_adjacency,
)
from zflock.store.tail import TAIL_FORMAT, tail_name  # noqa: F401
from zflock.store.writer import RunLogWriter  # noqa: F401
from zflock.store.reader import (  # noqa: F401
    RunReader, StoredArray, iter_records, open_run, read_meta, read_records, stack_records,
)
from zflock.store.legacy import convert_legacy, iter_legacy_records, main  # noqa: F401
