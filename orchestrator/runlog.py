"""The run directory: what a run leaves behind, written as it goes.

    RUN_DIR/
      scenario.toml   the resolved scenario (file + overrides) every process ran
      meta.json       run id, mode, scenario name and digest, overrides, sizes, true θ
      log.msgpack     a stream of msgpack maps, one per round (zflock/core/record.py), appended
                      and flushed as the run goes: a failed run keeps every round it logged
      arrays.npz      the same, stacked (written at the end, or rebuilt from log.msgpack
                      by ``rebuild_arrays``):
                        t, q, qd, q0, qd0, qdd0, adjacency   K+1 entries (k = 0..K, the
                                                             last is the final state)
                        u, v, v_dot, s, theta_hat, alpha, beta   K entries (k = 0..K−1)
                        delivered, dropped, delayed, noisy, saturated, u_applied
                                   K entries, only from a run with impairments
                                   (zflock/core/record.py)
      summary.json    the run's figures of merit (orchestrator/runner.py)
      *.png           figures
      logs/           each child process's stdout and stderr (distributed runs)

Arrays inside ``log.msgpack`` records are maps ``{"nd": 1, "dtype": "<f8", "shape": [...],
"data": <bytes>}``: readable with msgpack alone (``np.frombuffer(data, dtype).reshape(shape)``).
Reading back::

    import msgpack, numpy as np
    with open("log.msgpack", "rb") as f:
        for rec in msgpack.Unpacker(f, raw=False):
            ...
    arrays = np.load("arrays.npz")
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import msgpack
import numpy as np

from zflock.core.record import CONTROL_KEYS, OPTIONAL_KEYS, STATE_KEYS
from zflock.net.wire import pack_record  # the one record packer: telemetry's bytes are logged as they come

LOG_NAME = "log.msgpack"
ARRAYS_NAME = "arrays.npz"
META_NAME = "meta.json"


def _hook(obj):
    if obj.get("nd") == 1 and "data" in obj:
        return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
    return obj


def unpack_record(data: bytes) -> dict:
    return msgpack.unpackb(data, object_hook=_hook, raw=False)


class RunLogWriter:
    """Appends records to ``log.msgpack`` as they come; ``close`` writes ``arrays.npz``."""

    def __init__(self, run_dir: Path, meta: dict):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / META_NAME).write_text(json.dumps(meta, indent=2, default=_json_default))
        (self.run_dir / ARRAYS_NAME).unlink(missing_ok=True)  # never leave another run's arrays beside this log
        self._file = open(self.run_dir / LOG_NAME, "wb")
        self.rounds_logged = 0  # records with controls
        self.final_logged = False
        self.last_k = -1

    def write(self, record: dict) -> None:
        self.write_packed(pack_record(record), record)

    def write_packed(self, data: bytes, record: dict | None = None) -> None:
        self._file.write(data)
        self._file.flush()
        if record is not None:
            self.last_k = int(record["k"])
            if record.get("final"):
                self.final_logged = True
            else:
                self.rounds_logged += 1

    def close(self) -> None:
        if self._file.closed:
            return
        self._file.close()
        rebuild_arrays(self.run_dir)


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def iter_records(run_dir: Path) -> Iterator[dict]:
    """Every record of ``log.msgpack`` in order; a truncated last record (a crash mid-write)
    is dropped."""
    path = Path(run_dir) / LOG_NAME
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, object_hook=_hook, raw=False)
        try:
            for rec in unpacker:
                yield rec
        except (msgpack.OutOfData, ValueError):
            return


def read_records(run_dir: Path) -> list[dict]:
    return list(iter_records(run_dir))


def read_meta(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / META_NAME).read_text())


def stack_records(records: list[dict], n_agents: int) -> dict[str, np.ndarray]:
    """Stack records into arrays (see the module docstring for the layout)."""
    states = [r for r in records]
    controls = [r for r in records if not r.get("final")]
    out: dict[str, np.ndarray] = {}
    out["k"] = np.array([r["k"] for r in states], dtype=np.int64)
    out["t"] = np.array([r["t"] for r in states], dtype=float)
    for key in STATE_KEYS:
        out[key] = np.stack([np.asarray(r[key]) for r in states]) if states else np.empty((0,))
    adj = np.zeros((len(states), n_agents, n_agents + 1), dtype=bool)
    for kk, r in enumerate(states):
        for i0, ids in enumerate(r["neighbours"]):
            adj[kk, i0, list(ids)] = True
    out["adjacency"] = adj
    for key in CONTROL_KEYS:
        out[key] = np.stack([np.asarray(r[key]) for r in controls]) if controls else np.empty((0,))
    for key in OPTIONAL_KEYS:  # fault keys: in every round of a run with impairments, or in none
        if controls and all(key in r for r in controls):
            out[key] = np.stack([np.asarray(r[key]) for r in controls])
    return out


def rebuild_arrays(run_dir: Path) -> dict[str, np.ndarray]:
    run_dir = Path(run_dir)
    meta = read_meta(run_dir)
    arrays = stack_records(read_records(run_dir), int(meta["n_followers"]))
    np.savez_compressed(run_dir / ARRAYS_NAME, **arrays)
    return arrays


def read_arrays(run_dir: Path) -> dict[str, np.ndarray]:
    run_dir = Path(run_dir)
    path = run_dir / ARRAYS_NAME
    if not path.exists():
        return rebuild_arrays(run_dir)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
