"""Older run directories: the records of a ``log.msgpack`` (the log before the Zarr store),
and their conversion to ``store.zarr`` (``python -m zflock.store RUN_DIR ...``)."""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Iterator

import numpy as np

from zflock.store.format import LEGACY_LOG_NAME, STORE_NAME, StoreError
from zflock.store.reader import read_meta
from zflock.store.writer import RunLogWriter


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
    """``python -m zflock.store RUN_DIR ...``: convert older run directories."""
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print("usage: python -m zflock.store RUN_DIR ... (convert log.msgpack to store.zarr)", file=sys.stderr)
        return 2
    status = 0
    for d in args:
        try:
            print(convert_legacy(Path(d)))
        except (StoreError, OSError) as exc:
            print(f"zflock: {d}: {exc}", file=sys.stderr)
            status = 2
    return status
