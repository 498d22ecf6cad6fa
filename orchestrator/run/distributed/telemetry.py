"""The plant's telemetry taken in: parts decoded and checked (``wire.decode_telemetry_part``),
batches reassembled in order (``wire.TelemetryAssembler``: none lost, no two different
versions of one), every record in round order into the run's store and the live view's
feed; what is out of order, missing or conflicting is kept for the verdict.  No Zenoh:
testable with bytes alone."""
from __future__ import annotations

from typing import Callable

from zflock.store import StoreError
from zflock.core.outages import ANSWERED_KEY, OutageTracker
from zflock.net import wire

MAX_PROBLEMS = 20  # record problems kept (and written to events.log); the verdict names the first


def _same_outages(claimed, shown: list[dict]) -> bool:
    """The plant's list (in the order it lost them, perhaps cut short) against the
    telemetry's (by round, then follower): the same outages, whatever the order of those
    that began in one round (a host lost with two followers)."""
    if not isinstance(claimed, list) or len(claimed) > len(shown):
        return False
    if len(claimed) == len(shown):
        try:
            key = lambda o: (o["from_round"], o["follower"])  # noqa: E731
            return sorted(claimed, key=key) == sorted(shown, key=key)
        except (TypeError, KeyError):
            return False
    return all(o in shown for o in claimed)


class TelemetryIntake:
    """``handle(payload)`` takes one telemetry part; ``finish(claimed)`` releases what the
    assembler still holds once the plant's end event says how many batches it sent.

    ``rounds_logged`` (records with controls), ``last_k`` (the last round logged),
    ``final_logged`` and ``record_problems`` are what the verdict reads; ``outage_tracker``
    collects the lost followers from the records' ``answered`` flags when ``tolerant`` (the
    run's loss policy keeps lost followers).  ``writer`` (the store's) and ``feed`` (the live
    view's) are set by the run; ``store_error`` is the first failed write (a full disk).
    ``note_reject(key, why, payload)`` counts a rejected message; ``log_line(sender, level,
    text)`` writes to events.log; ``on_batch(took)`` is called after every batch released
    (``took``: whether it held a record to store)."""

    def __init__(self, run_id: str, key: str, dims: wire.Dims, rounds: int, limits: wire.Limits, *,
                 tolerant: bool, policy: str, note_reject: Callable, log_line: Callable,
                 on_batch: Callable[[bool], None] = lambda took: None):
        self.run_id, self.key, self.dims, self.rounds = run_id, key, dims, rounds
        self.assembler = wire.TelemetryAssembler(max_parts=limits.telemetry_parts, max_records=limits.telemetry_records)
        self.tolerant, self.policy = tolerant, policy
        self.outage_tracker = OutageTracker(dims.n)
        self.note_reject, self.log_line, self.on_batch = note_reject, log_line, on_batch
        self.writer = None
        self.feed = None
        self.rounds_logged = 0
        self.last_k = -1
        self.final_logged = False
        self.record_problems: list[str] = []
        self.store_error: str | None = None
        self._conflicts_logged = 0

    def handle(self, payload: bytes) -> None:
        try:
            part = wire.decode_telemetry_part(payload, run=self.run_id)
            batches = self.assembler.feed(part)
        except wire.WireError as exc:
            self.note_reject(self.key, str(exc), payload)
            return
        self.log_conflicts()
        for _seq, packed in batches:
            self.take(packed)

    def finish(self, claimed: int | None) -> None:
        """The batches the assembler still holds, released as far as ``claimed`` says."""
        for _seq, packed in self.assembler.finish(claimed):
            self.take(packed)
        self.log_conflicts()

    def log_conflicts(self) -> None:
        conflicts = self.assembler.conflicts
        while self._conflicts_logged < len(conflicts):
            self.log_line("orchestrator", "error", f"telemetry: {conflicts[self._conflicts_logged]} — a process "
                          "other than the plant publishes on its key (nothing authenticates senders with "
                          "--security off); the run cannot be reported ok")
            self._conflicts_logged += 1

    def take(self, packed: list[bytes]) -> None:
        """A released batch's records, in round order; a record out of order is kept out of
        the store and counted against the verdict."""
        records = []
        rounds = self.rounds
        columns: dict = {}  # the batch's arrays, one block per quantity (when each record decoded compiled)
        decoded = wire.unpack_records(packed, self.dims, columns)
        for rec in decoded:  # each a dict, or the WireError it raised
            if type(rec) is not dict:
                self.note_reject(self.key, f"a record of a telemetry batch: {rec}")
                self.problem(f"a telemetry record did not decode ({rec})")
                continue
            k, final = rec["k"], rec["final"]
            want = self.last_k + 1 if not self.final_logged else None
            if final and (want is None or k != want or k != rounds):
                self.problem(f"a final record for round {k} where round {want} was next (the run has {rounds} rounds)")
                continue
            if not final and (want is None or k < want or k >= rounds):
                self.problem(f"a record for round {k} where round {want} was next")
                continue
            if not final and k > want:
                self.problem(f"rounds {want}..{k - 1} missing from the telemetry")
            if self.tolerant and not final:
                answered = rec.get(ANSWERED_KEY)
                if answered is None:
                    self.problem(f"the record of round {k} has no '{ANSWERED_KEY}' (the run's "
                                 f"runtime.on_follower_loss is {self.policy!r})")
                    continue
                self.outage_tracker.feed(k, answered)
            records.append(rec)
            self.last_k = k
            if final:
                self.final_logged = True
            else:
                self.rounds_logged += 1
        if records:
            if self.writer is not None:
                try:
                    # the batch's rows in one copy per quantity (from the decoder's blocks if every record was taken)
                    self.writer.write_many(records, columns if len(records) == len(decoded) else None)
                except StoreError as exc:  # a full disk: the run stops (the rounds loop reads store_error)
                    self.store_error = self.store_error or str(exc)
            if self.feed is not None:
                self.feed.records(records)
        self.on_batch(bool(records))

    def verdict_problems(self, ended: wire.Event | None, error: str | None) -> list[str]:
        """What the telemetry says against a run being ok (the verdict): rounds or the final
        record missing after a 'finished' (only when there is no other error), batches lost
        or dropped by the plant, conflicting versions of a batch, records out of order, and
        outages the plant reported against those its telemetry shows."""
        planned = self.rounds
        problems = []
        if error is None:
            if ended is None:
                problems.append(f"the plant ended without reporting 'finished' ({self.rounds_logged} of {planned} "
                                "rounds logged)")
            elif self.rounds_logged != planned or not self.final_logged:
                claimed = ended.stats.get("rounds", ended.k)
                what = (f"{self.rounds_logged} of {planned} rounds"
                        + ("" if self.final_logged else " and no final record"))
                problems.append(f"the plant reported 'finished' after {claimed} of {planned} rounds, but {what} "
                                "were logged")
        lost = self.assembler.lost
        if lost:
            shown = ", ".join(map(str, lost[:8])) + (f" and {len(lost) - 8} more" if len(lost) > 8 else "")
            problems.append(f"telemetry batch{'es' if len(lost) > 1 else ''} {shown} lost")
        dropped = (ended.stats.get("telemetry_dropped") if ended is not None else None) or 0
        if isinstance(dropped, int) and dropped > 0:
            problems.append(f"the plant dropped {dropped} telemetry batches (its sender was blocked up to "
                            f"{ended.stats.get('telemetry_blocked_max_s')} s: a telemetry reader that stopped reading)")
        conflicts = self.assembler.conflicts
        if conflicts:
            problems.append(f"conflicting telemetry ({conflicts[0]}" + (f" and {len(conflicts) - 1} more"
                                                                        if len(conflicts) > 1 else "")
                            + "): another process publishes on the telemetry key")
        if self.record_problems:
            problems.append(f"telemetry records out of order ({self.record_problems[0]})")
        if self.tolerant and ended is not None and ended.kind == "finished":
            shown = self.outages()
            claimed, total = ended.stats.get("outages"), ended.stats.get("outages_total")
            if total != len(shown) or not _same_outages(claimed, shown):
                problems.append(f"the plant reported {total!r} outages ({str(claimed)[:200]}), the telemetry shows "
                                f"{len(shown)} ({str(shown)[:200]})")
        return problems

    def outages(self) -> list[dict]:
        """The lost followers the records show: [{follower, from_round, to_round}]."""
        return [dict(o) for o in self.outage_tracker.outages]

    def integrity(self, claimed: int | None) -> dict:
        """What the telemetry's checks found, for logs/distributed.json."""
        out = {"telemetry_lost": list(self.assembler.lost[:100]), "telemetry_conflicts": list(self.assembler.conflicts),
               "telemetry_duplicates": self.assembler.duplicates, "record_problems": list(self.record_problems),
               "telemetry_batches": {"claimed": claimed, "received": self.assembler.next_seq}}
        if self.tolerant:
            out["outages"] = self.outages()[:100]
        return out

    def problem(self, text: str) -> None:
        if len(self.record_problems) < MAX_PROBLEMS:
            self.record_problems.append(text)
            self.log_line("orchestrator", "error", f"telemetry: {text}")
