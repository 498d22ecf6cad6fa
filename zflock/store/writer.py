"""The store's writer: every record of a run into ``RUN_DIR/store.zarr``, chunk by chunk,
the partly filled chunk flushed to its tail file (the layout: zflock/store/__init__.py)."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.store import tail
from zflock.store.format import (
    _DIMS, _NOT_ARRAYS, _UNITS, BLOSC, FLUSH_BYTES, FLUSH_S, LEGACY_LOG_NAME, META_NAME,
    STORE_FORMAT, STORE_NAME, StoreError, as_value, atomic_write, chunk_rows_for, json_default,
    neighbours_to_adjacency, why,
)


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
            dims = tuple("follower" if (ax == 0 and size == n) else f"{name}_{ax}"
                         for ax, size in enumerate(self.shape))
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
    record; by default ``meta["log_every"]``, else 1).  Any OSError while writing becomes a
    ``StoreError`` (one line); after one the writer writes nothing more, and what was flushed
    before stays readable.

    Its state is one store's progress: ≈ 380 lines and more than twenty attributes because the
    crash-safety promise rests on them moving together: the rows received, buffered
    (``_fill``), in the tail file, in chunk files (``_stored_rows``, what the metadata
    names) and flushed (``_flushed_rows``, what a reader gets back) change in one step in
    ``_flush``; a class per count would make that step span objects.  (The tail file — its
    descriptor, length and frame appends — is the part that could stand alone.)"""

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
            atomic_write(self.run_dir / META_NAME, json.dumps(self.meta, indent=2, default=json_default).encode())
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
            v = as_value(value)
            if v is None:
                raise self._fail_value(f"record key {key!r} holds a {type(value).__name__}: "
                                       "only arrays and numbers are stored")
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
                # a copy: a caller may reuse its lists
                self._adj_neighbours = [list(ids) for ids in nb] if type(nb) is list else None
        arr.buf[start:i + len(records)] = self._adj_row

    def _value(self, record: dict, name: str, arr: _Array):
        v = record.get(name)
        if type(v) is np.ndarray and v.shape == arr.shape:  # the usual case, checked cheaply
            return v
        if name not in record:
            raise self._fail_value(f"record k={record.get('k')} lacks {name!r}, which earlier records carried")
        v = as_value(record[name])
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
        parts = tail.frame(self._chunk, lo, hi - lo, slices)
        if self._tail_fd is None:
            path = self.path / tail.tail_name(self._chunk)
            self._tail_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
            self._tail_bytes = 0
            parts.insert(0, tail.file_header(list(self._arrays), self._chunk, self.chunk_rows))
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
            (self.path / tail.tail_name(self._chunk)).unlink(missing_ok=True)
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
            v = as_value(value)
            if key not in values and key not in _NOT_ARRAYS and v is not None:
                values[key] = v
        self._final_arrays = {}
        for key, v in values.items():
            arr = _Array(key, v.dtype, v.shape, 1, self.n)
            arr.buf[0] = v
            (self.path / "final" / key).mkdir(exist_ok=True)
            atomic_write(self.path / "final" / key / ".".join(["0"] * (1 + v.ndim)), arr.encode())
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
        text = json.dumps(obj, default=json_default) if compact else json.dumps(obj, indent=1, default=json_default)
        atomic_write(self.path / rel, text.encode())

    def _remove_temporaries(self) -> None:
        for p in self.path.rglob(".*.tmp"):
            p.unlink(missing_ok=True)

    def _fail(self, exc: OSError, what: str) -> StoreError:
        try:
            self._close_tail()
        except OSError:
            pass
        where = exc.filename or self.path
        self.failed = f"{what} the run's store {self.path}: {why(exc)}" + (
            f" ({where})" if str(where) != str(self.path) else "")
        self.failed += f"; it holds the {self._flushed_rows} rounds flushed before"
        return StoreError(self.failed)

    def _fail_value(self, why: str) -> StoreError:
        self.failed = f"cannot store a record in {self.path}: {why}"
        return StoreError(self.failed)
