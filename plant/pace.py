"""The plant's pace keeper: when rounds may start, the orchestrator's controls that say so,
and the once-a-second health event.

The ``Pacer`` (zflock/core/pacing.py) says when round k may start: at once, at X × real
time, never while paused, n more rounds for a step.  The controls on ``control/plant``
(``wire.encode_control``: pause, resume, step, pace) set it; one is taken only if its
sequence number is above the last one taken (a replayed old control is rejected and
counted).  Pacing says only when a round runs, never what it computes.  ``RoundTimes``
keeps the rounds' start and end stamps (two stores a round, by the round loop), read once a
second into the "health" event (wire.HEALTH_FIELDS).
"""
from __future__ import annotations

from time import perf_counter

from zflock.core.pacing import Pacer, RoundTimes, pace_text
from zflock.net import wire
from zflock.net.inbox import Gate
from zflock.net.roleproc import cpu_s, rss_mb

HEALTH_S = 1.0
"""Wall time between two "health" events."""


class PaceKeeper:
    """The pacer, the controls taken (through ``gate``, queued for the main thread), the
    pause announced, the rounds' times.  Main thread, under the round loop's lock; ``log``
    is the plant's (set with ``Plant.log``)."""

    def __init__(self, *, dt_s: float, rounds: int, pace: float | None, start_paused: bool, control_key: str,
                 run_id: str, max_bytes: int):
        self.pacer = Pacer(dt_s, pace, paused=start_paused)
        self.dt_s, self.rounds = dt_s, rounds
        self.key, self.run_id = control_key, run_id
        self.log = None
        self.seq = 0  # the last control taken
        self.paused_by = {"cmd": "start", "seq": 0} if start_paused else None  # the control the pause came from
        self.announced: int | None = None  # the round the plant said it paused at (None: running, or said so)
        self.times = RoundTimes()  # the rounds' start and end stamps
        self.health_due = 0.0  # when the next health event is due (time.monotonic)
        self.gate = Gate("control", key=control_key, max_bytes=max_bytes, capacity=16,
                         prefixes=(wire.header_prefix("control", run_id),),
                         explain=lambda d: wire.explain_header(d, "control", run_id))  # queued for the main thread

    def start_timing(self, now: float) -> RoundTimes:
        """Round 0 starts: the rounds' times from here (its first second counts from now)."""
        self.times = RoundTimes()
        self.health_due = now + HEALTH_S
        return self.times

    def take_control(self, payload: bytes, at: int, waiting: int | None) -> bool:
        """A control from the orchestrator, acting from round ``at`` (the round waited for,
        ``waiting``, if no round is in flight): pause, resume, step or pace; one not newer
        than the last taken (a replay) or one that does not decode is rejected and counted.
        True if the plant must say now that it paused: a pause while it waits for the pace
        (otherwise it pauses at the end of the round under way)."""
        try:
            c = wire.decode_control(payload, run=self.run_id)
        except wire.WireError as exc:
            self.log.reject(self.key, str(exc), payload)
            return False
        if c.seq <= self.seq:
            self.log.reject(self.key, f"control {c.seq} ({c.cmd}) is not newer than the last one taken ({self.seq}):"
                                      " a replayed or reordered control", payload)
            return False
        self.seq = c.seq
        by = {"cmd": c.cmd, "seq": c.seq}
        pacer = self.pacer
        if c.cmd == "pause":
            if pacer.pause():
                self.paused_by = by
            return waiting is not None
        if c.cmd == "resume":
            if pacer.resume(at) and self.announced is not None:
                self.announced = None
                self.log.info(f"resumed at round {at} (control {c.seq}), {pace_text(pacer.pace)}",
                              stats={"paused": False, "k": at, "control": by})
        elif c.cmd == "step":
            halted = pacer.halted
            pacer.step(c.rounds, at)
            self.paused_by = by
            if halted:
                self.log.info(f"{c.rounds} round{'s' if c.rounds > 1 else ''} from round {at} (control {c.seq}), "
                              "then paused again", stats={"paused": True, "k": at, "step": c.rounds, "control": by})
        else:
            pacer.set_pace(c.pace, at)
            self.log.info(f"pace {pace_text(c.pace)} from round {at} (control {c.seq})",
                          stats={"pace": c.pace, "k": at, "control": by})
        return False

    def say_paused(self, k: int) -> None:
        """The plant is paused before round k: it says so, naming the control (once per pause:
        ``announced``)."""
        self.announced = k
        by = self.paused_by
        how = ("started paused (--start-paused)" if by is not None and by["cmd"] == "start"
               else f"control {by['seq']} ({by['cmd']})" if by is not None else "paused")
        self.log.info(f"paused at round {k} of {self.rounds} (t = {k * self.dt_s:g} s; {how}): no round in "
                      "flight, the round timeout does not run", stats={"paused": True, "k": k, "control": by})

    def health(self, now: float, last_started: int, last_ended: int, telemetry_waiting: int) -> None:
        """The "health" event (wire.HEALTH_FIELDS) of the rounds up to ``last_ended``."""
        self.health_due = now + HEALTH_S
        rate, p50, p99 = self.times.read(last_ended, perf_counter())
        k = max(last_started, 0)
        self.log.health({"k": k, "t": k * self.dt_s, "rounds_per_s": rate, "round_ms_p50": p50,
                         "round_ms_p99": p99, "paused": self.pacer.paused, "pace": self.pacer.pace,
                         "telemetry_waiting": telemetry_waiting, "rejected": self.log.rejected,
                         "cpu_s": cpu_s(), "rss_mb": rss_mb()})
