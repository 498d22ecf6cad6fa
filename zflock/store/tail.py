"""A chunk's tail file: the rows flushed since the chunk's last write, appended as frames
with their length and a CRC-32 (``TAIL_FORMAT``), read back up to the first damaged frame."""
from __future__ import annotations

import json
import struct
import zlib

import numpy as np

def tail_name(chunk: int) -> str:
    return f".tail.{chunk}"


TAIL_MAGIC = b"ZFT1"
TAIL_HEAD = struct.Struct("<4sI")  # magic, bytes of the JSON header that follows
TAIL_FRAME = struct.Struct("<4sQQQQI")  # magic, chunk, first row in the chunk, rows, payload bytes, CRC-32
TAIL_FORMAT = """\
A chunk's tail file ``store.zarr/.tail.<chunk>`` (present only while the chunk is being
filled; a store not closed may have one): ``b"ZFT1"``, u32 length, a JSON header
{"names": [...], "chunk", "chunk_rows"}, then frames, each ``b"ZFT1"``, u64 chunk, u64
first row (within the chunk), u64 rows m, u64 payload bytes, u32 CRC-32 of the payload,
and the payload: for each name in order, its m rows in C order, of the dtype in the
array's .zarray.  Frames follow each other row for row; a frame cut short or with a
wrong CRC (a writer killed inside its append) ends the file for a reader."""


# --------------------------------------------------------------------------- the writer


def frame(chunk: int, first: int, rows: int, slices: list) -> list:
    """A frame of ``rows`` rows starting at row ``first`` of ``chunk``: its header, then the
    arrays' slices as they are (to be written with one ``os.writev``)."""
    size, crc = 0, 0
    for part in slices:
        size += part.nbytes
        crc = zlib.crc32(part, crc)
    return [TAIL_FRAME.pack(TAIL_MAGIC, chunk, first, rows, size, crc), *slices]


def file_header(names: list[str], chunk: int, chunk_rows: int) -> bytes:
    """The bytes a tail file starts with: the magic, the length, and the JSON header."""
    head = json.dumps({"names": list(names), "chunk": chunk, "chunk_rows": chunk_rows}).encode()
    return TAIL_HEAD.pack(TAIL_MAGIC, len(head)) + head


def read_frames(data: bytes, chunk: int, arrays: dict, chunk_rows: int) -> tuple[int, dict[str, np.ndarray]]:
    """The rows of a tail file's whole frames, up to the first cut short or damaged, as
    ``(rows, {name: array})``; ``arrays`` maps each stored name to an object with ``dtype``
    and ``shape`` (the row's shape is ``shape[1:]``).  A file cut inside its header, or
    written for another chunk or other arrays, holds no rows: ``(0, {})``."""
    try:
        magic, n_head = TAIL_HEAD.unpack_from(data, 0)
        head = json.loads(data[TAIL_HEAD.size:TAIL_HEAD.size + n_head])
        names = list(head["names"])
        ok = magic == TAIL_MAGIC and head.get("chunk") == chunk and set(names) == set(arrays)
    except (struct.error, ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        return 0, {}
    specs = [arrays[name] for name in names]
    row_bytes = [a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64)) for a in specs]
    pos, rows, parts = TAIL_HEAD.size + n_head, 0, []
    while pos + TAIL_FRAME.size <= len(data):
        magic, c, first, m, size, crc = TAIL_FRAME.unpack_from(data, pos)
        payload = data[pos + TAIL_FRAME.size:pos + TAIL_FRAME.size + size]
        if (magic != TAIL_MAGIC or c != chunk or first != rows or rows + m > chunk_rows or size != m * sum(row_bytes)
                or len(payload) != size or zlib.crc32(payload) != crc):
            break
        parts.append(payload)
        rows += m
        pos += TAIL_FRAME.size + size
    if not rows:
        return 0, {}
    columns: dict[str, list] = {name: [] for name in names}
    for payload in parts:  # each frame: every array's rows in turn
        m = len(payload) // sum(row_bytes)
        offset = 0
        for name, a, rb in zip(names, specs, row_bytes):
            columns[name].append(np.frombuffer(payload, dtype=a.dtype, count=m * rb // a.dtype.itemsize,
                                               offset=offset).reshape((m,) + a.shape[1:]))
            offset += m * rb
    return rows, {name: np.concatenate(cols) for name, cols in columns.items()}
