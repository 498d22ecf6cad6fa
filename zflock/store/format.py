"""The store's names, layout constants and small helpers shared by the writer and the reader
(the layout itself: zflock/store/__init__.py)."""
from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np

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




def json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def atomic_write(path: Path, data: bytes) -> None:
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


def why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def as_value(value):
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
