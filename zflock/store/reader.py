"""The store's reader: ``open_run`` and ``RunReader`` (a run's arrays whole, in blocks of
rows, or as records, the tail of a store not closed included), and the records of short
runs stacked in memory."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.store import tail
from zflock.store.format import (
    BLOCK_BYTES, CHUNK_ROWS_MAX, LEGACY_LOG_NAME, META_NAME, STORE_FORMAT, STORE_NAME, SUMMARY_NAME, StoreError,
    adjacency_to_neighbours, neighbours_to_adjacency, why,
)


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
                                 f"convert it with `python -m zflock.store {self.run_dir}`")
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
            data = (self.path / tail.tail_name(chunk)).read_bytes()
        except FileNotFoundError:
            return
        except OSError as exc:
            raise StoreError(f"{self.path / tail.tail_name(chunk)}: unreadable ({why(exc)})") from None
        rows, columns = tail.read_frames(data, chunk, self._arrays, C)
        if not rows:
            return
        for name, column in columns.items():
            self._arrays[name].add_tail(chunk, column)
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
