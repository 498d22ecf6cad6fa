"""Telemetry (wire schema v3): a batch of packed log records split in parts of at most
``PART_BYTES``, and ``TelemetryAssembler``, which rebuilds the batches in order and
counts duplicates, conflicts and lost batches."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Sequence

import msgpack

from zflock.net.wire.fields import _int
from zflock.net.wire.header import WireError, _as_msg, _check, _header, _pack

PART_BYTES = 32 * 1024
"""Largest telemetry chunk: well under the ~49 KB a lowlatency Zenoh link carries."""


@dataclass(frozen=True)
class TelemetryPart:
    k: int  # first round in the batch
    seq: int  # batch number, 0, 1, 2, ... per run
    part: int
    parts: int
    n_records: int
    last_k: int
    data: bytes


def encode_telemetry(packed_records: Sequence[bytes], first_k: int, last_k: int, seq: int,
                     run: str) -> list[bytes]:
    """A batch of packed records as one or more telemetry messages of ≤ PART_BYTES data."""
    blob = msgpack.packb(list(packed_records), use_bin_type=True)
    chunks = [blob[i:i + PART_BYTES] for i in range(0, len(blob), PART_BYTES)] or [b""]
    out = []
    for j, chunk in enumerate(chunks):
        msg = _header("telemetry", run, first_k, "plant", None)
        msg.update(seq=int(seq), part=j, parts=len(chunks), n_records=len(packed_records),
                   last_k=int(last_k), data=chunk)
        out.append(_pack(msg, limit=None))
    return out


def decode_telemetry_part(data: bytes, *, run: str) -> TelemetryPart:
    msg = _as_msg(data)
    _check(msg, "telemetry", run, "plant", None)
    parts = _int(msg.get("parts"), "parts", 1, 1 << 20)
    chunk = msg.get("data")
    if type(chunk) is not bytes or len(chunk) > PART_BYTES:
        raise WireError("telemetry part without valid 'data'")
    return TelemetryPart(
        k=msg["k"], seq=_int(msg.get("seq"), "seq"), part=_int(msg.get("part"), "part", 0, parts - 1),
        parts=parts, n_records=_int(msg.get("n_records"), "n_records"),
        last_k=_int(msg.get("last_k"), "last_k"), data=chunk,
    )


class TelemetryAssembler:
    """Rebuilds the plant's telemetry batches from their parts, and keeps what it hands on
    honest when another process publishes on the telemetry key too.

    The plant sends batches 0, 1, 2, ... in order, each in parts 0 .. parts−1.  ``feed``
    returns the batches that became complete and in sequence with it (several when it
    fills a gap), as ``(seq, records)``.  A part whose (batch, part) was taken already is a
    duplicate (counted) if its bytes are the same and a *conflict* if not: the first one is
    kept — without authentication nothing says which one is the plant's — and
    ``conflicts`` says so, so the run is not reported ok.  A batch still missing when
    ``hold`` later batches are complete is counted lost (``lost``) and skipped, so a lost
    batch costs its own rounds and no more; a part of it arriving after that is a conflict.
    Memory stays bounded: batches ``next_seq .. next_seq + 4·hold`` only, each of at most
    ``max_parts`` parts and ``max_records`` records (``Limits``)."""

    def __init__(self, max_parts: int = 1 << 20, max_records: int = 1 << 20, hold: int = 8):
        self.next_seq = 0
        self.last_k = -1
        self.hold = int(hold)
        self.max_parts, self.max_records = int(max_parts), int(max_records)
        self.duplicates = 0
        self.conflicts: list[str] = []
        self.lost: list[int] = []
        self._open: dict[int, dict] = {}  # seq -> {"parts", "n_records", "last_k", "k", "data": {part: bytes}}
        self._taken: dict[int, dict[int, bytes]] = {}  # released seq -> {part: digest}
        self._skipped: set[int] = set()

    @staticmethod
    def _digest(data: bytes) -> bytes:
        return hashlib.blake2b(data, digest_size=16).digest()

    def _conflict(self, text: str) -> None:
        if len(self.conflicts) < 100:
            self.conflicts.append(text)

    def feed(self, part: TelemetryPart) -> list[tuple[int, list[bytes]]]:
        seq, j = part.seq, part.part
        if seq < self.next_seq:
            taken = self._taken.get(seq)
            if taken is None:
                if seq in self._skipped:
                    self._conflict(f"part {j} of telemetry batch {seq} arrived after the batch was counted lost")
                else:
                    raise WireError(f"telemetry batch {seq} is too old to check (batch {self.next_seq} is next)")
            elif taken.get(j) == self._digest(part.data):
                self.duplicates += 1
            else:
                self._conflict(f"two different versions of part {j} of telemetry batch {seq} "
                               f"(rounds {part.k}..{part.last_k})")
            return []
        if seq > self.next_seq + 4 * self.hold:
            raise WireError(f"telemetry batch {seq} is too far ahead (batch {self.next_seq} is next)")
        if part.parts > self.max_parts or part.n_records > self.max_records:
            raise WireError(f"telemetry batch {seq} claims {part.parts} parts / {part.n_records} records; "
                            f"this run's batches have at most {self.max_parts} / {self.max_records}")
        batch = self._open.get(seq)
        if batch is None:
            batch = self._open[seq] = {"parts": part.parts, "n_records": part.n_records, "last_k": part.last_k,
                                       "k": part.k, "data": {}}
        elif (part.parts, part.n_records, part.last_k, part.k) != (batch["parts"], batch["n_records"],
                                                                   batch["last_k"], batch["k"]):
            self._conflict(f"two different headers for telemetry batch {seq}")
            return []
        have = batch["data"].get(j)
        if have is not None:
            if have == part.data:
                self.duplicates += 1
            else:
                self._conflict(f"two different versions of part {j} of telemetry batch {seq} "
                               f"(rounds {part.k}..{part.last_k})")
            return []
        batch["data"][j] = part.data
        return self._release()

    def _complete(self, seq: int) -> bool:
        b = self._open.get(seq)
        return b is not None and len(b["data"]) == b["parts"]

    def _release(self, final: bool = False) -> list[tuple[int, list[bytes]]]:
        out = []
        while True:
            if self._complete(self.next_seq):
                got = self._take(self.next_seq)
                if got is not None:
                    out.append((self.next_seq, got))
            elif final and any(s > self.next_seq for s in self._open) or (
                    sum(1 for s in self._open if s > self.next_seq and self._complete(s)) >= self.hold):
                self._open.pop(self.next_seq, None)
                self.lost.append(self.next_seq)
                self._skipped.add(self.next_seq)
            else:
                return out
            self.next_seq += 1
            self._taken.pop(self.next_seq - 4096, None)

    def _take(self, seq: int) -> list[bytes] | None:
        batch = self._open.pop(seq)
        parts = [batch["data"][j] for j in range(batch["parts"])]
        self._taken[seq] = {j: self._digest(d) for j, d in enumerate(parts)}
        try:
            items = msgpack.unpackb(b"".join(parts), raw=False)
        except Exception as exc:  # noqa: BLE001
            items = exc
        if type(items) is not list or len(items) != batch["n_records"] or not all(type(b) is bytes for b in items):
            self._conflict(f"telemetry batch {seq} does not decode to {batch['n_records']} packed records "
                           "(a part that is not the plant's?)")
            self.lost.append(seq)
            return None
        self.last_k = batch["last_k"]
        return items

    def finish(self, batches: int | None = None) -> list[tuple[int, list[bytes]]]:
        """At the end of the run: release what is complete, count what is missing as lost
        (up to ``batches``, the number the plant says it sent, when known)."""
        out = self._release(final=True)
        if self._open:  # an incomplete last batch
            last = max(self._open)
            self.lost.extend(range(self.next_seq, last + 1))
            self._skipped.update(range(self.next_seq, last + 1))
            self.next_seq = last + 1
        if batches is not None and self.next_seq < batches:
            self.lost.extend(range(self.next_seq, batches))
            self._skipped.update(range(self.next_seq, batches))
            self.next_seq = batches
        self._open.clear()
        return out
