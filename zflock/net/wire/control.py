"""The orchestrator's control of the plant (wire schema v3): pause, resume, step n rounds,
pace X, each with a sequence number the plant takes only once."""
from __future__ import annotations

from dataclasses import dataclass

from zflock.core.pacing import MAX_STEP_ROUNDS
from zflock.net.wire.fields import _float, _int, _str
from zflock.net.wire.header import _BIG_K, WireError, _as_msg, _check, _header, _pack


CONTROL_CMDS = ("pause", "resume", "step", "pace")
MAX_PACE = 1e9


@dataclass(frozen=True)
class Control:
    """A control the orchestrator sends the plant (``encode_control``)."""

    cmd: str  # one of CONTROL_CMDS
    seq: int  # ≥ 1, counting up in each run
    k: int  # the orchestrator's last logged round when it sent it (for the log only)
    rounds: int | None = None  # step: how many rounds
    pace: float | None = None  # pace: × real time, None = as fast as it goes


def encode_control(cmd: str, *, run: str, seq: int, k: int = 0, rounds: int | None = None,
                   pace: float | None = None) -> bytes:
    """A pause / resume / step (``rounds``) / pace (``pace``, None: as fast as it goes)."""
    if cmd not in CONTROL_CMDS:
        raise WireError(f"unknown control {cmd!r} (controls: {', '.join(CONTROL_CMDS)})")
    msg = _header("control", run, max(int(k), 0), "orchestrator", None)
    msg["cmd"] = cmd
    msg["seq"] = int(seq)
    if cmd == "step":
        if rounds is None:
            raise WireError("a step control names its rounds")
        msg["rounds"] = int(rounds)
    elif cmd == "pace":
        msg["pace"] = None if pace is None else float(pace)
    return _pack(msg)


def decode_control(data: "bytes | dict", *, run: str) -> Control:
    """A control from the orchestrator, every field checked (a step's ``rounds`` a whole
    number ≥ 1, a pace finite and > 0 or nil); WireError names what is wrong."""
    msg = _as_msg(data)
    _check(msg, "control", run, "orchestrator", None)
    cmd = _str(msg.get("cmd"), "cmd", 16)
    if cmd not in CONTROL_CMDS:
        raise WireError(f"unknown control {cmd!r} (controls: {', '.join(CONTROL_CMDS)})")
    seq = _int(msg.get("seq"), "seq", 1, _BIG_K)
    rounds = pace = None
    if cmd == "step":
        rounds = _int(msg.get("rounds"), "rounds", 1, MAX_STEP_ROUNDS)
    elif cmd == "pace":
        if "pace" not in msg:
            raise WireError("a 'pace' control without the field 'pace' (nil: as fast as it goes)")
        if msg["pace"] is not None:
            pace = _float(msg["pace"], "pace")
            if not 0.0 < pace <= MAX_PACE:
                raise WireError(f"field 'pace' = {pace!r} is outside (0, {MAX_PACE:g}]")
    return Control(cmd=cmd, seq=seq, k=msg["k"], rounds=rounds, pace=pace)
