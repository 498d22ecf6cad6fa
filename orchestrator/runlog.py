"""The run directory and its store: what a run leaves behind, written as it goes.

    RUN_DIR/
      scenario.toml   the resolved scenario (file + overrides) every process ran
      meta.json       run id, mode, scenario name and digest, overrides, sizes, true θ
      store.zarr/     the run's numbers, one array per quantity, written in chunks as the run
                      goes (a Zarr format 2 group: zarr-python, xarray, Dask, MATLAB's and
                      Julia's Zarr readers open it; layout below)
      summary.json    the run's figures of merit (orchestrator/runner.py)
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
from __future__ import annotations

import json
import os
import shutil
import struct
import sys
import time
import uuid
import zlib
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.errors import RunError

STORE_NAME = "store.zarr"
META_NAME = "meta.json"
SUMMARY_NAME = "summary.json"
LEGACY_LOG_NAME = "log.msgpack"
STORE_FORMAT = 1  # zflock's layout version inside the Zarr group

FLUSH_S = 1.0  # the partly filled chunk reaches the disk at least this often
FLUSH_BYTES = 256 << 10  # ... and once this many bytes of its rows wait (checked after each batch written)
BLOCK_BYTES = 4 << 20  # readers go through a store in blocks of about this size (at least one chunk)
CHUNK_TARGET_BYTES = 4 << 20
CHUNK_ROWS_MIN, CHUNK_ROWS_MAX = 64, 4096
BLOSC = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}

_DIMS = {  # record key -> names of its axes after "round"
    "k": (), "t": (),
    "q": ("follower", "coord"), "qd": ("follower", "coord"),
    "q0": ("coord",), "qd0": ("coord",), "qdd0": ("coord",),
    "adjacency": ("follower", "agent"),
    "u": ("follower", "coord"), "v": ("follower", "coord"), "v_dot": ("follower", "coord"),
    "s": ("follower", "coord"), "theta_hat": ("follower", "param"), "alpha": ("follower", "agent"),
    "beta": ("follower",),
}
_UNITS = {"t": "s", "k": "round"}
_NOT_ARRAYS = {"final", "neighbours"}


class StoreError(RunError):
    """The store cannot be written or read; the message is one line naming the path and cause."""


# --------------------------------------------------------------------------- small helpers


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def _atomic_write(path: Path, data: bytes) -> None:
    """``data`` to ``path`` via a temporary file renamed over it: a reader (or a killed
    writer) sees the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _as_value(value):
    """A record value as a numpy value: arrays, numbers, and the wire's array maps
    (``{"nd": 1, "dtype", "shape", "data"}``, how extra fields arrive in telemetry)."""
    if isinstance(value, dict) and value.get("nd") == 1 and "data" in value:
        return np.frombuffer(value["data"], dtype=np.dtype(value["dtype"])).reshape(value["shape"])
    if isinstance(value, (np.ndarray, np.generic, bool, int, float)):
        return np.asarray(value)
    return None


def neighbours_to_adjacency(neighbours, n: int) -> np.ndarray:
    """Follower i's neighbour ids (0 = leader), row i−1 -> (n, n+1) bool: one scatter."""
    A = np.zeros((n, n + 1), dtype=bool)
    lens = [len(ids) for ids in neighbours]
    if sum(lens):
        cols = np.fromiter((j for ids in neighbours for j in ids), dtype=np.int64, count=sum(lens))
        A[np.repeat(np.arange(len(lens)), lens), cols] = True
    return A


def adjacency_to_neighbours(A: np.ndarray) -> list[list[int]]:
    return [np.flatnonzero(row).tolist() for row in A]


def chunk_rows_for(row_bytes: int) -> int:
    """Rows per chunk: a power of two giving chunks of about CHUNK_TARGET_BYTES."""
    rows = max(1, CHUNK_TARGET_BYTES // max(1, row_bytes))
    rows = 1 << (rows.bit_length() - 1)
    return int(min(CHUNK_ROWS_MAX, max(CHUNK_ROWS_MIN, rows)))


def tail_name(chunk: int) -> str:
    return f".tail.{chunk}"


_TAIL_MAGIC = b"ZFT1"
_TAIL_HEAD = struct.Struct("<4sI")  # magic, bytes of the JSON header that follows
_TAIL_FRAME = struct.Struct("<4sQQQQI")  # magic, chunk, first row in the chunk, rows, payload bytes, CRC-32
TAIL_FORMAT = """\
A chunk's tail file ``store.zarr/.tail.<chunk>`` (present only while the chunk is being
filled; a store not closed may have one): ``b"ZFT1"``, u32 length, a JSON header
{"names": [...], "chunk", "chunk_rows"}, then frames, each ``b"ZFT1"``, u64 chunk, u64
first row (within the chunk), u64 rows m, u64 payload bytes, u32 CRC-32 of the payload,
and the payload: for each name in order, its m rows in C order, of the dtype in the
array's .zarray.  Frames follow each other row for row; a frame cut short or with a
wrong CRC (a writer killed inside its append) ends the file for a reader."""


# --------------------------------------------------------------------------- the writer


class _Array:
    """One stored quantity: its buffer of the current chunk (rows in C order: a row is
    one contiguous copy in, the tail file's frames are slices of it) and its Zarr
    metadata.  A chunk is encoded once, when it is full or the store closes."""

    def __init__(self, name: str, dtype: np.dtype, shape: tuple, chunk_rows: int, n: int):
        self.name = name
        self.dtype = np.dtype(dtype)
        self.shape = tuple(shape)
        self.row_bytes = self.dtype.itemsize * int(np.prod(self.shape, dtype=np.int64))
        self.buf = np.zeros((chunk_rows,) + self.shape, dtype=self.dtype)
        dims = _DIMS.get(name)
        if dims is None or len(dims) != len(self.shape):
            dims = tuple("follower" if (ax == 0 and size == n) else f"{name}_{ax}" for ax, size in enumerate(self.shape))
        self.attrs = {"_ARRAY_DIMENSIONS": ["round", *dims]}
        if name in _UNITS:
            self.attrs["units"] = _UNITS[name]

    def zarray(self, rows: int, chunk_rows: int) -> dict:
        kind = self.dtype.kind
        # integers and booleans get no fill value: readers that mask the fill value (xarray's
        # decoding does) would turn every round 0 and every absent edge into NaN
        fill = None if kind in "biu" else "NaN"
        return {"zarr_format": 2, "shape": [rows, *self.shape], "chunks": [chunk_rows, *self.shape],
                "dtype": self.dtype.str, "compressor": dict(BLOSC), "fill_value": fill, "order": "F",
                "filters": None, "dimension_separator": "."}

    def encode(self) -> bytes:
        # Fortran order: the transposed C-contiguous array has exactly those bytes.  Blosc
        # in this thread only: its worker threads would compete with the run's processes
        # for the cores (the same bytes either way)
        codec, blosc = _codec()
        data = np.ascontiguousarray(self.buf.transpose())
        threads, blosc.use_threads = blosc.use_threads, False
        try:
            return codec.encode(data)
        finally:
            blosc.use_threads = threads


_CODEC = None


def _codec():
    """(the chunks' codec, numcodecs.blosc), imported on first use (≈ 40 ms of CPU)."""
    global _CODEC
    if _CODEC is None:
        import numcodecs
        from numcodecs import blosc

        _CODEC = (numcodecs.get_codec(BLOSC), blosc)
    return _CODEC


class RunLogWriter:
    """Writes every record handed to ``write`` into ``RUN_DIR/store.zarr`` (see the module
    docstring), chunk by chunk; ``close`` writes the last chunk, the final record and marks
    the store complete.  ``log_every`` = m keeps rounds k ≡ 0 (mod m) only (and the final
    record; by default ``meta["log_every"]``, else 1).  Any OSError while writing becomes a ``StoreError`` (one line); after one the
    writer writes nothing more, and what was flushed before stays readable."""

    def __init__(self, run_dir: Path, meta: dict, *, log_every: int | None = None, flush_s: float = FLUSH_S,
                 chunk_rows: int | None = None):
        if log_every is None:
            log_every = int(meta.get("log_every", 1))
        if int(log_every) < 1:
            raise ValueError(f"log_every = {log_every}, need >= 1")
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / STORE_NAME
        self.log_every = int(log_every)
        self.flush_s = float(flush_s)
        self._chunk_rows_fixed = chunk_rows
        self.n = int(meta.get("n_followers", 0))
        self.meta = dict(meta, log_every=self.log_every)
        self.rounds_logged = 0  # records with controls received (whether stored or skipped)
        self.rows = 0  # rows stored (rounds with controls that were kept)
        self.final_logged = False
        self.last_k = -1
        self.failed: str | None = None
        self._arrays: dict[str, _Array] | None = None
        self._fill = 0  # rows of the current chunk in the buffers
        self._chunk = 0  # index of the current chunk
        self._flushed_rows = 0  # rows a reader gets back after a crash (chunk files and the tail file)
        self._stored_rows = 0  # rows in chunk files, named by the metadata
        self._last_flush = time.monotonic()
        self._closed = False
        self._final: dict | None = None
        self._adj_neighbours: list | None = None  # the last record's neighbour lists and their a_ij row
        self._adj_row: np.ndarray | None = None
        self._tail_fd: int | None = None  # the current chunk's tail file (rows flushed before it is full)
        self._tail_rows = 0  # rows of the current chunk in it
        self._tail_bytes = 0  # its length
        self._row_bytes = 0  # bytes of one row, every quantity (known once the first record came)
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            _atomic_write(self.run_dir / META_NAME, json.dumps(self.meta, indent=2, default=_json_default).encode())
            for stale in (LEGACY_LOG_NAME, "arrays.npz"):  # never leave another run's numbers beside this store
                (self.run_dir / stale).unlink(missing_ok=True)
            if self.path.exists():
                shutil.rmtree(self.path)
            self.path.mkdir()
            self._write_json(".zgroup", {"zarr_format": 2})
            self._write_metadata(every_file=True)
        except OSError as exc:
            raise self._fail(exc, "cannot create") from None

    # ----------------------------------------------------------------- public

    def write(self, record: dict) -> None:
        """Take one record (zflock/core/record.py, plus any extra fixed-shape keys)."""
        self.write_many((record,))

    def write_many(self, records, columns: dict | None = None) -> None:
        """Take records in round order (a telemetry batch): the same as ``write`` of each,
        with every array's rows copied into the chunk in one step per array.  ``columns``
        (zflock/net/wire.py ``unpack_records``): key → array whose row j is
        ``records[j][key]``, for some keys; those are copied from it, not gathered."""
        if self.failed is not None or self._closed:
            return
        rows = []
        kept = []
        for j, record in enumerate(records):
            k = int(record["k"])
            self.last_k = k
            if record.get("final"):
                self.final_logged = True
                self._final = record
                continue
            self.rounds_logged += 1
            if k % self.log_every:
                continue
            rows.append(record)
            kept.append(j)
        if columns and len(kept) != len(records):
            keep = np.array(kept, dtype=np.intp)
            columns = {key: col[keep] for key, col in columns.items()}
        while rows:
            if self._arrays is None:
                self._create(rows[0])
            take = self.chunk_rows - self._fill
            if take < len(rows):
                self._put(rows[:take], {key: col[:take] for key, col in columns.items()} if columns else None)
                rows = rows[take:]
                columns = {key: col[take:] for key, col in columns.items()} if columns else None
            else:
                self._put(rows, columns)
                rows = []
            if self._fill == self.chunk_rows:
                self._flush(full=True)
        if self._fill and (time.monotonic() - self._last_flush >= self.flush_s
                           or (self._fill - self._tail_rows) * self._row_bytes >= FLUSH_BYTES):
            self._flush(full=False)

    def write_packed(self, data: bytes, record: dict) -> None:
        """Telemetry's path: the decoded record is stored (the packed bytes are not kept)."""
        self.write(record)

    def flush(self) -> None:
        """Write what is buffered now (the partly filled chunk's new rows, to its tail file)."""
        if self.failed is None and not self._closed and self._arrays is not None and self._fill:
            self._flush(full=False)

    def close(self) -> None:
        """Write the last chunk, the final record, and mark the store complete.  Raises
        StoreError if that fails (once: a failed writer's close does nothing)."""
        if self._closed:
            return
        self._closed = True
        if self.failed is not None:
            self._close_tail()
            return
        try:
            if self._arrays is not None and self._fill:
                self._write_chunk()
                self._flushed_rows = self._stored_rows = self.rows
            if self._final is not None:
                self._write_final(self._final)
            self._write_metadata(complete=True)
            self._drop_tail()
            self._remove_temporaries()
        except OSError as exc:
            raise self._fail(exc, "cannot write") from None

    # ----------------------------------------------------------------- internals

    def _create(self, record: dict) -> None:
        specs: dict[str, tuple[np.dtype, tuple]] = {"k": (np.dtype(np.int64), ()), "t": (np.dtype(np.float64), ())}
        for key in STATE_KEYS:
            specs[key] = (np.dtype(np.float64), np.shape(record[key]))
        specs["adjacency"] = (np.dtype(bool), (self.n, self.n + 1))
        for key in CONTROL_KEYS:
            specs[key] = (np.dtype(np.float64), np.shape(record[key]))
        for key, value in record.items():  # extra fixed-shape keys, stored as they are
            if key in specs or key in _NOT_ARRAYS:
                continue
            v = _as_value(value)
            if v is None:
                raise self._fail_value(f"record key {key!r} holds a {type(value).__name__}: only arrays and numbers are stored")
            specs[key] = (v.dtype, v.shape)
        row_bytes = max(dt.itemsize * int(np.prod(sh, dtype=np.int64)) for dt, sh in specs.values())
        rows = self._chunk_rows_fixed or chunk_rows_for(row_bytes)
        self.chunk_rows = int(rows)
        self._arrays = {name: _Array(name, dt, sh, self.chunk_rows, self.n) for name, (dt, sh) in specs.items()}
        self._row_bytes = sum(arr.buf[0].nbytes for arr in self._arrays.values())
        try:
            for name, arr in self._arrays.items():
                (self.path / name).mkdir(exist_ok=True)
                self._write_json(f"{name}/.zattrs", arr.attrs)
            self._write_metadata(every_file=True)
        except OSError as exc:
            raise self._fail(exc, "cannot write") from None

    def _put(self, records: list, columns: dict | None = None) -> None:
        """``records`` (at most the chunk's free rows) into the buffers at the fill
        (``columns``: see ``write_many``)."""
        i, m = self._fill, len(records)
        for name, arr in self._arrays.items():
            col = columns.get(name) if columns else None
            if col is not None and col.shape[1:] == arr.shape and col.dtype == arr.dtype and len(col) == m:
                arr.buf[i:i + m] = col  # the batch's rows of this quantity, one copy
            elif name == "adjacency":
                self._put_adjacency(arr, records, i)
            elif name == "k" or name == "t":
                values = [r.get(name) for r in records]
                if all(type(v) is int or type(v) is float for v in values):
                    arr.buf[i:i + m] = values
                else:
                    for j, r in enumerate(records):
                        arr.buf[i + j] = self._value(r, name, arr)
            elif m == 1:
                arr.buf[i] = self._value(records[0], name, arr)
            else:
                dt, shape = arr.dtype, arr.shape
                values = [r.get(name) for r in records]
                block = None
                if all(type(v) is np.ndarray and v.shape == shape and v.dtype is dt for v in values):
                    try:  # the usual case: one copy of the rows' bytes (C-contiguous arrays only)
                        block = np.frombuffer(b"".join(values), dtype=dt)
                    except (TypeError, BufferError, ValueError):
                        block = None
                if block is not None:
                    arr.buf[i:i + m] = block.reshape((m,) + shape)
                else:
                    for j, r in enumerate(records):
                        arr.buf[i + j] = self._value(r, name, arr)
        self._fill += m
        self.rows += m

    def _put_adjacency(self, arr: _Array, records: list, i: int) -> None:
        """a_ij of each record from its neighbour lists; a round whose lists equal the
        previous round's (most rounds: the graph changes seldom) copies that row."""
        start = i  # rows start .. i + j − 1 hold self._adj_row, not yet written
        for j, r in enumerate(records):
            nb = r["neighbours"]
            try:
                same = type(nb) is list and nb == self._adj_neighbours
            except (TypeError, ValueError):  # rows that are not lists of ints
                same = False
            if not same:
                if i + j > start:
                    arr.buf[start:i + j] = self._adj_row
                start = i + j
                self._adj_row = neighbours_to_adjacency(nb, self.n)
                self._adj_neighbours = [list(ids) for ids in nb] if type(nb) is list else None  # a copy: a caller may reuse its lists
        arr.buf[start:i + len(records)] = self._adj_row

    def _value(self, record: dict, name: str, arr: _Array):
        v = record.get(name)
        if type(v) is np.ndarray and v.shape == arr.shape:  # the usual case, checked cheaply
            return v
        if name not in record:
            raise self._fail_value(f"record k={record.get('k')} lacks {name!r}, which earlier records carried")
        v = _as_value(record[name])
        if v is None or v.shape != arr.shape:
            raise self._fail_value(f"record k={record.get('k')}: {name!r} has shape {np.shape(record[name])}, "
                                   f"earlier records {arr.shape}")
        return v

    def _flush(self, full: bool) -> None:
        """A full chunk: its chunk files (new files: a chunk is written once), then the
        consolidated metadata naming its rows, then its tail file goes.  A partly filled
        one: the rows since the last flush appended to the chunk's tail file."""
        try:
            if full:
                self._write_chunk()
                self._flushed_rows = self._stored_rows = self.rows
                self._write_metadata()
                self._drop_tail()
            elif self._fill > self._tail_rows:
                self._append_tail()
                self._flushed_rows = self.rows
        except OSError as exc:
            raise self._fail(exc, "cannot write") from None
        self._last_flush = time.monotonic()
        if full:
            self._chunk += 1
            self._fill = 0
            for arr in self._arrays.values():
                arr.buf[...] = 0

    def _append_tail(self) -> None:
        """Rows ``_tail_rows .. _fill`` of the current chunk as one frame at the end of its
        tail file (``TAIL_FORMAT``): one append, no file rewritten."""
        lo, hi = self._tail_rows, self._fill
        slices = [arr.buf[lo:hi] for arr in self._arrays.values()]  # contiguous: written as they are
        size, crc = 0, 0
        for part in slices:
            size += part.nbytes
            crc = zlib.crc32(part, crc)
        parts = [_TAIL_FRAME.pack(_TAIL_MAGIC, self._chunk, lo, hi - lo, size, crc)] + slices
        if self._tail_fd is None:
            path = self.path / tail_name(self._chunk)
            self._tail_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
            self._tail_bytes = 0
            head = json.dumps({"names": list(self._arrays), "chunk": self._chunk,
                               "chunk_rows": self.chunk_rows}).encode()
            parts.insert(0, _TAIL_HEAD.pack(_TAIL_MAGIC, len(head)) + head)
        total = sum(memoryview(p).nbytes for p in parts)
        try:
            done = os.writev(self._tail_fd, parts)
            if done < total:  # a short write (a disk about full): the rest in plain writes
                rest = memoryview(b"".join(memoryview(p).cast("B") for p in parts))[done:]
                while rest:
                    rest = rest[os.write(self._tail_fd, rest):]
        except OSError:  # a full disk: the frame cut back off (the file ends at its last whole frame)
            try:
                os.ftruncate(self._tail_fd, self._tail_bytes)
            except OSError:
                pass
            raise
        self._tail_bytes += total
        self._tail_rows = hi

    def _close_tail(self) -> None:
        if self._tail_fd is not None:
            os.close(self._tail_fd)
            self._tail_fd = None

    def _drop_tail(self) -> None:
        """The current chunk's tail file, once its rows are in chunk files named by the metadata."""
        if self._tail_fd is not None:
            self._close_tail()
            (self.path / tail_name(self._chunk)).unlink(missing_ok=True)
        self._tail_rows = 0

    def _write_chunk(self) -> None:
        """The current chunk's files, written straight to their names (no temporary file
        renamed): a chunk is written once, and no metadata names its rows before all its
        files are whole, so a writer killed in between leaves a part of a file that no
        reader reads.  A failed write (a full disk) removes its part."""
        for name, arr in self._arrays.items():
            path = self.path / name / ".".join([str(self._chunk)] + ["0"] * len(arr.shape))
            try:
                with open(path, "wb") as f:
                    f.write(arr.encode())
            except OSError:
                path.unlink(missing_ok=True)
                raise

    def _write_final(self, record: dict) -> None:
        (self.path / "final").mkdir(exist_ok=True)
        self._write_json("final/.zgroup", {"zarr_format": 2})
        self._write_json("final/.zattrs", {"k": int(record["k"]), "t": float(record["t"])})
        values = {"k": np.asarray(int(record["k"]), dtype=np.int64), "t": np.asarray(float(record["t"]))}
        for key in STATE_KEYS:
            values[key] = np.asarray(record[key], dtype=float)
        values["adjacency"] = neighbours_to_adjacency(record["neighbours"], self.n)
        for key, value in record.items():
            v = _as_value(value)
            if key not in values and key not in _NOT_ARRAYS and v is not None:
                values[key] = v
        self._final_arrays = {}
        for key, v in values.items():
            arr = _Array(key, v.dtype, v.shape, 1, self.n)
            arr.buf[0] = v
            (self.path / "final" / key).mkdir(exist_ok=True)
            _atomic_write(self.path / "final" / key / ".".join(["0"] * (1 + v.ndim)), arr.encode())
            self._write_json(f"final/{key}/.zattrs", arr.attrs)
            self._write_json(f"final/{key}/.zarray", arr.zarray(1, 1))
            self._final_arrays[key] = arr

    def _group_attrs(self, complete: bool) -> dict:
        return {"zflock_store": STORE_FORMAT, "complete": complete, "rounds": self._stored_rows,
                "rounds_received": self.rounds_logged, "log_every": self.log_every,
                "final_logged": complete and self._final is not None,
                "chunk_rows": getattr(self, "chunk_rows", None), "run_id": self.meta.get("run_id")}

    def _write_metadata(self, complete: bool = False, every_file: bool = False) -> None:
        """.zmetadata, the consolidated metadata (what readers use, the one file a flush
        rewrites); with ``complete`` or ``every_file`` (the store's creation) also every
        array's .zarray and the group's .zattrs, written before it."""
        group_attrs = self._group_attrs(complete)
        consolidated = {".zgroup": {"zarr_format": 2}, ".zattrs": group_attrs}
        every_file = every_file or complete
        for name, arr in (self._arrays or {}).items():
            za = arr.zarray(self._stored_rows, self.chunk_rows)
            if every_file:
                self._write_json(f"{name}/.zarray", za)
            consolidated[f"{name}/.zarray"] = za
            consolidated[f"{name}/.zattrs"] = arr.attrs
        if complete and self._final is not None:
            consolidated["final/.zgroup"] = {"zarr_format": 2}
            consolidated["final/.zattrs"] = {"k": int(self._final["k"]), "t": float(self._final["t"])}
            for key, arr in self._final_arrays.items():
                consolidated[f"final/{key}/.zarray"] = arr.zarray(1, 1)
                consolidated[f"final/{key}/.zattrs"] = arr.attrs
        if every_file:
            self._write_json(".zattrs", group_attrs)
        self._write_json(".zmetadata", {"zarr_consolidated_format": 1, "metadata": consolidated}, compact=True)

    def _write_json(self, rel: str, obj: dict, compact: bool = False) -> None:
        # compact: json's C encoder (with an indent json encodes in Python, ≈ 10× slower)
        text = json.dumps(obj, default=_json_default) if compact else json.dumps(obj, indent=1, default=_json_default)
        _atomic_write(self.path / rel, text.encode())

    def _remove_temporaries(self) -> None:
        for p in self.path.rglob(".*.tmp"):
            p.unlink(missing_ok=True)

    def _fail(self, exc: OSError, what: str) -> StoreError:
        try:
            self._close_tail()
        except OSError:
            pass
        where = exc.filename or self.path
        self.failed = f"{what} the run's store {self.path}: {_why(exc)}" + (
            f" ({where})" if str(where) != str(self.path) else "")
        self.failed += f"; it holds the {self._flushed_rows} rounds flushed before"
        return StoreError(self.failed)

    def _fail_value(self, why: str) -> StoreError:
        self.failed = f"cannot store a record in {self.path}: {why}"
        return StoreError(self.failed)


# --------------------------------------------------------------------------- the reader


class StoredArray:
    """One array of the store, read chunk by chunk (our own reader of the layout the writer
    writes: Zarr format 2, one compressor, C or F order within a chunk).  zarr-python reads
    the same files; this reader avoids its per-read cost (≈ 2 ms a call) and its decoding
    threads, whose per-thread malloc arenas grew the process by tens of MB over long reads.
    The last chunk decoded is kept, so consecutive reads of nearby rows decode it once."""

    def __init__(self, path: Path, zarray: dict):
        import numcodecs

        self.path = path
        self.shape = tuple(zarray["shape"])
        self.chunks = tuple(zarray["chunks"])
        self.dtype = np.dtype(zarray["dtype"])
        self.order = zarray.get("order", "C")
        self.sep = zarray.get("dimension_separator", ".")
        self.codec = numcodecs.get_codec(zarray["compressor"]) if zarray.get("compressor") else None
        fill = zarray.get("fill_value")
        self.fill = np.nan if fill == "NaN" else (0 if fill is None else fill)
        self._cached: tuple[int, np.ndarray] | None = None
        self._tail: tuple[int, np.ndarray] | None = None  # (chunk, its rows from the tail file)

    def add_tail(self, chunk: int, rows: np.ndarray) -> None:
        """Rows of chunk ``chunk`` (the one after the last in chunk files) from its tail file."""
        self._tail = (int(chunk), rows)
        self.shape = (chunk * self.chunks[0] + len(rows),) + self.shape[1:]
        self._cached = None

    def __len__(self) -> int:
        return self.shape[0]

    def chunk(self, c: int) -> np.ndarray:
        """Chunk ``c`` (rows c·C .. (c+1)·C − 1) decoded, full size."""
        if self._cached is not None and self._cached[0] == c:
            return self._cached[1]
        if self._tail is not None and self._tail[0] == c:
            arr = np.full(self.chunks, self.fill, dtype=self.dtype)
            arr[:len(self._tail[1])] = self._tail[1]
            self._cached = (c, arr)
            return arr
        key = self.sep.join([str(c)] + ["0"] * (len(self.shape) - 1))
        try:
            data = (self.path / key).read_bytes()
        except FileNotFoundError:
            arr = np.full(self.chunks, self.fill, dtype=self.dtype)
        else:
            raw = self.codec.decode(data) if self.codec is not None else data
            flat = np.frombuffer(raw, dtype=self.dtype)
            arr = flat.reshape(self.chunks[::-1]).transpose() if self.order == "F" else flat.reshape(self.chunks)
        self._cached = (c, arr)
        return arr

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` (clipped to the array) as a new array."""
        stop = min(stop, self.shape[0])
        start = min(max(0, start), stop)
        out = np.empty((stop - start,) + self.shape[1:], dtype=self.dtype)
        C = self.chunks[0]
        for c in range(start // C, (stop - 1) // C + 1 if stop > start else start // C):
            lo, hi = max(start, c * C), min(stop, (c + 1) * C)
            out[lo - start:hi - start] = self.chunk(c)[lo - c * C:hi - c * C]
        return out

    def take(self, rows: np.ndarray) -> np.ndarray:
        """Rows at the (sorted) indices ``rows``."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty((len(rows),) + self.shape[1:], dtype=self.dtype)
        C = self.chunks[0]
        for c in np.unique(rows // C):
            sel = (rows // C) == c
            out[sel] = self.chunk(int(c))[rows[sel] - c * C]
        return out


class RunReader:
    """A run directory, read: ``meta``, ``summary``, the store's quantities as whole arrays
    (``array``) or in blocks of rows (``iter_blocks``), the ``final`` record, and
    ``records()`` in the old per-round record form (for the monitor's replay and compare).

    ``rounds`` is the number of rows stored, ``complete`` whether the writer closed the
    store (a killed run's store is readable up to its last flush, and says so here).
    What it reads is the consolidated metadata (``.zmetadata``), the snapshot the writer
    updates last, and for a store not closed the rows of the tail file after the last
    chunk (``tail_rows`` of them).  Raises StoreError (one line) when the directory holds no readable store."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / STORE_NAME
        if not self.run_dir.is_dir():
            raise StoreError(f"{self.run_dir}: no such run directory")
        if not self.path.is_dir():
            if (self.run_dir / LEGACY_LOG_NAME).exists():
                raise StoreError(f"{self.run_dir}: an older run directory (log.msgpack, no {STORE_NAME}); "
                                 f"convert it with `python -m orchestrator.runlog {self.run_dir}`")
            raise StoreError(f"{self.run_dir}: not a run directory (no {STORE_NAME})")
        try:
            meta = json.loads((self.path / ".zmetadata").read_text())["metadata"]
            self.attrs = dict(meta[".zattrs"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise StoreError(f"{self.path}: not a readable store ({type(exc).__name__}: {exc})") from None
        if self.attrs.get("zflock_store") != STORE_FORMAT:
            raise StoreError(f"{self.path}: not a zflock store of format {STORE_FORMAT} (attrs {self.attrs})")
        try:
            self._arrays = {key[:-len("/.zarray")]: StoredArray(self.path / key[:-len("/.zarray")], za)
                            for key, za in meta.items() if key.endswith("/.zarray") and key.count("/") == 1}
            self._final = {key.split("/")[1]: StoredArray(self.path / key.rsplit("/", 1)[0], za)
                           for key, za in meta.items() if key.startswith("final/") and key.endswith("/.zarray")}
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{self.path}: not a readable store ({type(exc).__name__}: {exc})") from None
        self.rounds = len(self._arrays["k"]) if "k" in self._arrays else 0
        self.complete = bool(self.attrs.get("complete"))
        self.log_every = int(self.attrs.get("log_every", 1))
        self.chunk_rows = int(self.attrs.get("chunk_rows") or CHUNK_ROWS_MAX)
        self.tail_rows = 0  # rows read from the tail file of a store not closed
        if not self.complete and "k" in self._arrays:
            self._read_tail()

    def _read_tail(self) -> None:
        """A store not closed: the rows flushed to the tail file of the chunk after the last
        one in chunk files (``TAIL_FORMAT``), up to the first frame cut short or damaged."""
        C = self._arrays["k"].chunks[0]
        if self.rounds % C:
            return  # only a closed store ends inside a chunk
        chunk = self.rounds // C
        try:
            data = (self.path / tail_name(chunk)).read_bytes()
        except FileNotFoundError:
            return
        except OSError as exc:
            raise StoreError(f"{self.path / tail_name(chunk)}: unreadable ({_why(exc)})") from None
        try:
            magic, n_head = _TAIL_HEAD.unpack_from(data, 0)
            head = json.loads(data[_TAIL_HEAD.size:_TAIL_HEAD.size + n_head])
            names = list(head["names"])
            ok = magic == _TAIL_MAGIC and head.get("chunk") == chunk and set(names) == set(self._arrays)
        except (struct.error, ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            return  # a tail file cut inside its header holds no rows
        arrays = [self._arrays[name] for name in names]
        row_bytes = [a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64)) for a in arrays]
        pos, rows, parts = _TAIL_HEAD.size + n_head, 0, []
        while pos + _TAIL_FRAME.size <= len(data):
            magic, c, first, m, size, crc = _TAIL_FRAME.unpack_from(data, pos)
            payload = data[pos + _TAIL_FRAME.size:pos + _TAIL_FRAME.size + size]
            if (magic != _TAIL_MAGIC or c != chunk or first != rows or rows + m > C or size != m * sum(row_bytes)
                    or len(payload) != size or zlib.crc32(payload) != crc):
                break
            parts.append(payload)
            rows += m
            pos += _TAIL_FRAME.size + size
        if not rows:
            return
        offset = 0
        columns = {name: [] for name in names}
        for payload in parts:  # each frame: every array's rows in turn
            m = len(payload) // sum(row_bytes)
            offset = 0
            for name, a, rb in zip(names, arrays, row_bytes):
                columns[name].append(np.frombuffer(payload, dtype=a.dtype, count=m * rb // a.dtype.itemsize,
                                                   offset=offset).reshape((m,) + a.shape[1:]))
                offset += m * rb
        for name, a in zip(names, arrays):
            a.add_tail(chunk, np.concatenate(columns[name]))
        self.tail_rows = rows
        self.rounds += rows

    # ----------------------------------------------------------------- run directory

    @property
    def meta(self) -> dict:
        return read_meta(self.run_dir)

    @property
    def summary(self) -> dict | None:
        p = self.run_dir / SUMMARY_NAME
        return json.loads(p.read_text()) if p.exists() else None

    def describe(self) -> str:
        """One line: how many rounds the store holds and whether the run reached its end."""
        every = f" (every {self.log_every}th round)" if self.log_every > 1 else ""
        if self.complete:
            end = "and the final state" if self.final is not None else "and no final state (the run ended early)"
            return f"{self.rounds} rounds{every} {end}"
        return (f"{self.rounds} rounds{every}, up to its last flush: the store was not closed "
                f"(the run was killed or crashed)")

    # ----------------------------------------------------------------- arrays

    def quantities(self) -> list[str]:
        return list(self._arrays)

    def stored(self, name: str) -> StoredArray:
        try:
            return self._arrays[name]
        except KeyError:
            raise StoreError(f"{self.path}: no quantity {name!r} (has {', '.join(self._arrays)})") from None

    def array(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows ``start:stop`` of one quantity (all of them by default), in memory."""
        return self.stored(name).read(start, self.rounds if stop is None else stop)

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """The rows at the sorted indices ``rows`` of one quantity."""
        return self.stored(name).take(rows)

    def block_rows(self, names: Iterable[str], target_bytes: int | None = None) -> int:
        """Rows per block so that one block of ``names`` is about ``target_bytes`` (default
        ``BLOCK_BYTES``; a multiple of the chunk rows)."""
        target_bytes = BLOCK_BYTES if target_bytes is None else target_bytes
        row = sum(self._arrays[n].dtype.itemsize * int(np.prod(self._arrays[n].shape[1:], dtype=np.int64))
                  for n in names)
        chunks = max(1, target_bytes // max(1, row * self.chunk_rows))
        return int(chunks * self.chunk_rows)

    def iter_blocks(self, names: Iterable[str] | None = None, rows: int | None = None,
                    start: int = 0, stop: int | None = None) -> Iterator[dict[str, np.ndarray]]:
        """``{name: rows of it}`` for consecutive blocks of rows (each block also carries
        ``_start``, its first row index); memory is one block, whatever the run's length."""
        names = list(self._arrays) if names is None else list(names)
        for n in names:
            self.stored(n)
        rows = rows or self.block_rows(names)
        stop = self.rounds if stop is None else min(stop, self.rounds)
        for s in range(start, stop, rows):
            e = min(s + rows, stop)
            block = {n: self._arrays[n].read(s, e) for n in names}
            block["_start"] = s
            yield block

    @property
    def final(self) -> dict | None:
        """The final record's arrays (k = rounds planned), or None."""
        if not self._final:
            return None
        return {name: a.read(0, 1)[0] for name, a in self._final.items()}

    # ----------------------------------------------------------------- records

    def iter_records(self, rows: int | None = None) -> Iterator[dict]:
        """The stored rounds as log records (zflock/core/record.py: neighbours from the
        adjacency, every other quantity as stored), then the final record if there is one."""
        names = self.quantities()
        for block in self.iter_blocks(names, rows=rows):
            for r in range(len(block["k"])):
                rec = {"k": int(block["k"][r]), "t": float(block["t"][r]), "final": False}
                for n in names:
                    if n not in ("k", "t", "adjacency"):
                        rec[n] = block[n][r]
                rec["neighbours"] = adjacency_to_neighbours(block["adjacency"][r])
                yield rec
        fin = self.final
        if fin is not None:
            rec = {"k": int(fin["k"]), "t": float(fin["t"]), "final": True}
            for n, v in fin.items():
                if n not in ("k", "t", "adjacency"):
                    rec[n] = v
            rec["neighbours"] = adjacency_to_neighbours(fin["adjacency"])
            yield rec


def open_run(run_dir: Path) -> RunReader:
    """Open a run directory for reading (see ``RunReader``)."""
    return RunReader(Path(run_dir))


def read_meta(run_dir: Path) -> dict:
    path = Path(run_dir) / META_NAME
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise StoreError(f"{run_dir}: not a run directory (no {META_NAME})") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{path}: unreadable ({exc})") from None


def iter_records(run_dir: Path) -> Iterator[dict]:
    """Every stored record of the run in order, then the final record (see
    ``RunReader.iter_records``); memory is one block of rows."""
    return open_run(run_dir).iter_records()


def read_records(run_dir: Path) -> list[dict]:
    """All records in a list (short runs and tests; long runs: ``iter_records``)."""
    return list(iter_records(run_dir))


def stack_records(records: list[dict], n_agents: int) -> dict[str, np.ndarray]:
    """Records (in memory: short runs, tests) stacked into whole arrays: k, t, the state
    keys and ``adjacency`` with K+1 rows (the final record last), the control keys with K."""
    controls = [r for r in records if not r.get("final")]
    out: dict[str, np.ndarray] = {
        "k": np.array([r["k"] for r in records], dtype=np.int64),
        "t": np.array([r["t"] for r in records], dtype=float),
    }
    for key in STATE_KEYS:
        out[key] = np.stack([np.asarray(r[key]) for r in records]) if records else np.empty((0,))
    out["adjacency"] = np.stack([neighbours_to_adjacency(r["neighbours"], n_agents) for r in records]) \
        if records else np.zeros((0, n_agents, n_agents + 1), dtype=bool)
    for key in CONTROL_KEYS:
        out[key] = np.stack([np.asarray(r[key]) for r in controls]) if controls else np.empty((0,))
    return out


# --------------------------------------------------------------------------- older runs


def iter_legacy_records(log_path: Path) -> tuple[Iterator[dict], dict]:
    """The records of an older run's ``log.msgpack``; ``state["truncated"]`` is set when
    it ends inside a record."""
    import msgpack

    def hook(obj):
        if obj.get("sparse") == "rows-fill":  # α as zflock/net/wire.py pack_record packs it since wire v3
            from zflock.net.wire import unpack_alpha

            return unpack_alpha(obj, len(obj["fill"]) // 8)
        if obj.get("nd") == 1 and "data" in obj:
            return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
        return obj

    state = {"truncated": False, "records": 0}

    def gen():
        with open(log_path, "rb") as f:
            unpacker = msgpack.Unpacker(f, object_hook=hook, raw=False)
            while True:
                try:
                    rec = unpacker.unpack()
                except msgpack.OutOfData:
                    state["truncated"] = unpacker.tell() != os.fstat(f.fileno()).st_size
                    return
                except ValueError as exc:
                    state["truncated"] = True
                    state["error"] = str(exc)
                    return
                state["records"] += 1
                yield rec

    return gen(), state


def convert_legacy(run_dir: Path) -> str:
    """Write ``store.zarr`` from an older run's ``log.msgpack`` (kept); returns a line
    saying what was converted."""
    run_dir = Path(run_dir)
    meta = read_meta(run_dir)
    recs, state = iter_legacy_records(run_dir / LEGACY_LOG_NAME)
    work = run_dir / ".convert"  # the writer clears its own directory: keep log.msgpack out of its way
    writer = RunLogWriter(work, meta)
    for rec in recs:
        writer.write(rec)
    writer.close()
    shutil.rmtree(run_dir / STORE_NAME, ignore_errors=True)
    os.replace(work / STORE_NAME, run_dir / STORE_NAME)
    shutil.rmtree(work, ignore_errors=True)
    line = f"{run_dir}: {state['records']} records converted to {STORE_NAME}"
    if state["truncated"]:
        line += " (log.msgpack ends inside a record: the rounds after the last whole one are lost)"
    return line


def main(argv: list[str] | None = None) -> int:
    """``python -m orchestrator.runlog RUN_DIR ...``: convert older run directories."""
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print("usage: python -m orchestrator.runlog RUN_DIR ... (convert log.msgpack to store.zarr)", file=sys.stderr)
        return 2
    status = 0
    for d in args:
        try:
            print(convert_legacy(Path(d)))
        except (StoreError, OSError) as exc:
            print(f"zflock: {d}: {exc}", file=sys.stderr)
            status = 2
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
