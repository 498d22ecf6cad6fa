"""The size limits of one run's messages (wire schema v3): ``Limits``, the largest payload
of each type the run's scenario can produce, checked on a payload's length before it is
decoded (zflock/net/inbox.py)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zflock.core.pacing import MAX_STEP_ROUNDS
from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.core.types import AgentOutput, LeaderState, Measurement
from zflock.net.wire.control import encode_control
from zflock.net.wire.events import MAX_EVENT_BYTES
from zflock.net.wire.header import _BIG_K, Dims
from zflock.net.wire.leader import MAX_LEADER_BATCH, encode_leader_request, encode_leader_states
from zflock.net.wire.records import _RECORD_SHAPES, pack_record
from zflock.net.wire.rounds import encode_measurement, encode_output
from zflock.net.wire.telemetry import PART_BYTES, encode_telemetry


_EXTRA_BYTES = 256  # room for fields a newer sender adds (a decoder ignores them)


@dataclass(frozen=True)
class Limits:
    """The largest payload [bytes] of each message type of one run, checked on a payload's
    length before it is decoded or even copied out of Zenoh (zflock/net/inbox.py).

    Each is the length of the largest message this run's scenario can produce, encoded by
    the family's encoder — every follower in range of every other and of the leader (a
    measurement of n neighbours), round and sequence numbers as large as a header allows,
    the round-0 scenario digest — plus ``_EXTRA_BYTES``.  A telemetry batch holds at most
    ``runtime.telemetry_batch_rounds`` records in at most ``telemetry_parts`` parts (its
    records sized for twice the base record and 4 KB, room for the optional per-round
    fields of zflock/core/record.py)."""

    meas: int
    ctrl: int
    leader_req: int
    leader_state: int
    telemetry: int  # one telemetry part
    telemetry_records: int  # records in one batch
    telemetry_parts: int  # parts of one batch
    event: int = MAX_EVENT_BYTES
    control: int = 0  # a pause / resume / step / pace control

    @classmethod
    def of(cls, sc, run: str) -> "Limits":
        key = (sc.digest, run, int(sc.n_followers), int(sc.dof), int(sc.model.n_params),
               int(sc.runtime.leader_batch_rounds), int(sc.runtime.telemetry_batch_rounds))
        got = _LIMITS.get(key)
        if got is None:
            if len(_LIMITS) > 8:
                _LIMITS.clear()
            got = _LIMITS[key] = cls._of(sc, run)
        return got

    @classmethod
    def _of(cls, sc, run: str) -> "Limits":
        dims = Dims.of(sc)
        n, p = dims.n, dims.p
        digest = sc.digest
        zeros = (0.0,) * p
        meas = Measurement(round=0, follower_id=n, q=zeros, qd=zeros, neighbour_ids=tuple(range(n)),
                           rel_q=(zeros,) * n, rel_qd=(zeros,) * n)
        out = AgentOutput(round=0, follower_id=n, u=zeros, v=zeros, v_dot=zeros, s=zeros,
                          theta_hat=(0.0,) * dims.n_params, alpha=(1.0,) * n + (0.0,), beta=0.0)  # every α_ij listed
        z = np.zeros(p)
        batch = [LeaderState(round=j, t=0.0, q=z, qd=z, qdd=z) for j in range(int(sc.runtime.leader_batch_rounds))]
        k_growth = 8  # round 0 packs k in 1 byte, the largest round in 9
        records = int(sc.runtime.telemetry_batch_rounds)
        part = encode_telemetry([b"\0" * PART_BYTES], _BIG_K, _BIG_K, _BIG_K, run)[0]
        record = _worst_record(dims)
        parts = -(-(records * (2 * record + 4096) + 16) // PART_BYTES)
        return cls(
            meas=len(encode_measurement(meas, run, digest)) + k_growth + _EXTRA_BYTES,
            ctrl=len(encode_output(out, run, digest)) + k_growth + _EXTRA_BYTES,
            leader_req=len(encode_leader_request(_BIG_K, run, MAX_LEADER_BATCH)) + _EXTRA_BYTES,
            leader_state=len(encode_leader_states(batch, run, digest)) + k_growth + _EXTRA_BYTES,
            telemetry=len(part) + 16 + _EXTRA_BYTES,
            telemetry_records=records,
            telemetry_parts=parts,
            control=max(len(encode_control("step", run=run, seq=_BIG_K, k=_BIG_K, rounds=MAX_STEP_ROUNDS)),
                        len(encode_control("pace", run=run, seq=_BIG_K, k=_BIG_K, pace=1.0 / 3.0))) + _EXTRA_BYTES,
        )


_LIMITS: dict = {}
"""Limits made, by scenario digest, run and sizes (the fork server makes a run's once)."""


def _worst_record(dims: Dims) -> int:
    """Packed size [bytes] of the largest log record of ``dims`` (every agent a neighbour,
    every α_ij moved)."""
    rec: dict = {"k": _BIG_K, "t": 0.0, "final": False}
    for key in STATE_KEYS + CONTROL_KEYS:
        rec[key] = np.zeros(_RECORD_SHAPES[key](dims))
    rec["alpha"] = np.ones(_RECORD_SHAPES["alpha"](dims))  # every α_ij listed but α_ii
    rec["alpha"][np.arange(dims.n), np.arange(1, dims.n + 1)] = 0.0
    rec["neighbours"] = [list(range(dims.n)) for _ in range(dims.n)]
    return len(pack_record(rec))
