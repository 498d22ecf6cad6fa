"""Events (wire schema v3): a process's text events to the orchestrator (log, ready,
finished, abort, stop, rejected), their printable texts, and the plant's once-a-second
"health" stats, every field checked (``HEALTH_FIELDS``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from zflock.net.wire.fields import _str
from zflock.net.wire.header import WireError, _as_msg, _check, _header, _pack, printable

MAX_TEXT = 2000
"""Longest event text [characters]; longer texts are cut (also to fit ``MAX_EVENT_BYTES``)."""
MAX_EVENT_BYTES = 12_000
"""Largest encoded event: its text, a few header fields and a small ``stats`` map."""
EVENT_KINDS = ("log", "ready", "finished", "abort", "stop", "rejected", "health")
LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True)
class Event:
    kind: str  # one of EVENT_KINDS
    level: str  # one of LEVELS
    text: str  # printable: one line (``printable``)
    sender: str
    k: int
    who: str | None = None  # the process an abort names (as the sender says: not checked)
    stats: dict = field(default_factory=dict)


def encode_event(kind: str, text: str, *, run: str, sender: str, k: int = 0, level: str = "info",
                 who: str | None = None, stats: dict | None = None) -> bytes:
    """An event; its text is cut to ``MAX_TEXT`` characters, and further if the message
    would exceed ``MAX_EVENT_BYTES``."""
    if kind not in EVENT_KINDS:
        raise WireError(f"unknown event kind {kind!r}")
    if level not in LEVELS:
        raise WireError(f"unknown event level {level!r}")
    msg = _header("event", run, max(int(k), 0), sender, None)
    text = str(text)[:MAX_TEXT]
    msg.update(kind=kind, level=level, text=text)
    if who is not None:
        msg["who"] = who
    if stats:
        msg["stats"] = stats
    data = _pack(msg, limit=None)
    while len(data) > MAX_EVENT_BYTES and msg["text"]:
        msg["text"] = msg["text"][:len(msg["text"]) // 2]
        data = _pack(msg, limit=None)
    if len(data) > MAX_EVENT_BYTES:
        raise WireError(f"an event of {len(data)} bytes exceeds the {MAX_EVENT_BYTES}-byte limit")
    return data


def decode_event(data: bytes, *, run: str, sender: str | None = None) -> Event:
    msg = _as_msg(data)
    _check(msg, "event", run, sender, None)
    kind = _str(msg.get("kind"), "kind")
    if kind not in EVENT_KINDS:
        raise WireError(f"unknown event kind {kind!r}")
    level = _str(msg.get("level"), "level")
    if level not in LEVELS:
        raise WireError(f"unknown event level {level!r}")
    who = msg.get("who")
    if who is not None:
        who = _str(who, "who")
    stats = msg.get("stats", {})
    if type(stats) is not dict:
        raise WireError("field 'stats' is not a map")
    if kind == "health":
        stats = check_health(stats)
    return Event(kind=kind, level=level, text=printable(_str(msg.get("text"), "text", MAX_TEXT)),
                 sender=_str(msg["from"], "from", 64), k=msg["k"], who=None if who is None else printable(who),
                 stats=stats)


# ----------------------------------------------------------------------------- health


_BIG = 1e15  # the largest time, rate or size a health field may carry
HEALTH_FIELDS = {
    # name: (types allowed, least value, largest value); None allowed where listed
    "k": ((int,), 0, 1 << 62),  # the last round started
    "t": ((float, int), -_BIG, _BIG),  # its simulated time [s]
    "rounds_per_s": ((float, int, type(None)), 0.0, _BIG),  # rounds ended over the last second
    "round_ms_p50": ((float, int, type(None)), 0.0, _BIG),  # busy span of a round (start to controls applied)
    "round_ms_p99": ((float, int, type(None)), 0.0, _BIG),
    "paused": ((bool,), None, None),
    "pace": ((float, int, type(None)), 0.0, _BIG),  # × real time; None: as fast as it goes
    "telemetry_waiting": ((int,), 0, 1 << 40),  # batches in the plant's telemetry sender
    "rejected": ((int,), 0, 1 << 62),  # messages the plant rejected so far
    "cpu_s": ((float, int), 0.0, _BIG),  # the plant's CPU so far
    "rss_mb": ((float, int), 0.0, _BIG),  # its resident memory now
}
"""The stats of a "health" event (the plant's, once a second): every field required, of
these types and within these bounds; further fields are dropped."""


def check_health(stats: dict) -> dict:
    """A "health" event's stats, checked field by field (``HEALTH_FIELDS``), as a new map
    of exactly those fields; WireError names the first that fails."""
    out = {}
    for name, (types, lo, hi) in HEALTH_FIELDS.items():
        if name not in stats:
            raise WireError(f"health field '{name}' missing")
        x = stats[name]
        if type(x) not in types:
            raise WireError(f"health field '{name}' is {type(x).__name__}")
        if x is not None and lo is not None:
            if type(x) is float and not math.isfinite(x):
                raise WireError(f"health field '{name}' = {x!r} is not finite")
            if not lo <= x <= hi or (name == "pace" and x <= 0):
                raise WireError(f"health field '{name}' = {x!r} is out of range")
        out[name] = float(x) if float in types and type(x) is int else x
    return out
