"""Pace, pause and step of a distributed run, as the orchestrator asks for them and as the
plant says it did them.  The plant is started with ``--pace`` / ``--start-paused`` and then
steered with controls on ``control/plant`` (zflock/net/wire.py "control"; access control
lets only this orchestrator send them, only the plant receive them), each with the next
sequence number.  What was asked is what the watchdog expects: while a pause was asked for
there is no stall verdict; paced, a round may take its paced time too.  The plant says
when it paused, resumed or changed its pace and which control did it; one this orchestrator
did not send (a forged control with ``--security off``) is named (``foreign``), and the
watchdog names it once the quiet time passes its limit.  No Zenoh: the publisher is given."""
from __future__ import annotations

import math
from typing import Callable

from zflock.core.pacing import check_pace, pace_text
from zflock.net import wire

MAX_CONTROLS_KEPT = 4096  # controls remembered (keys held down): the plant names the last few only
MAX_FOREIGN = 20


class PlantSteering:
    """``send(cmd, value)`` a control; ``on_key(ch, rate)`` what a terminal key asks
    (orchestrator/run/console.py); ``on_plant(stats)`` what the plant says it did;
    ``hold_cause()`` why the plant holds its rounds when that is not as asked.

    ``pace`` (× real time, None: as fast as it goes) and ``paused_asked`` are what this
    orchestrator asked for; ``plant_paused`` the plant's last "paused" stats while it
    says it is paused; ``foreign`` what it says controls this orchestrator did not send did.
    ``display`` (orchestrator/run/progress.py) shows the pace and the pause; ``log_line``
    writes to events.log; ``keys_active()`` says whether a terminal's keys could resume a
    plant started paused by hand."""

    def __init__(self, run_id: str, dt_s: float, pace: float | None, start_paused: bool, *,
                 log_line: Callable[[str, str, str], None], keys_active: Callable[[], bool] = lambda: False):
        self.run_id, self.dt_s = run_id, float(dt_s)
        self.pace = check_pace(pace)
        self.paused_asked = bool(start_paused)
        self.log_line, self.keys_active = log_line, keys_active
        self.publisher = None  # the control/plant publisher, once the session is open
        self.display = None
        self.seq = 0
        self.sent: dict[int, str] = {}  # seq -> cmd of every control sent
        self.plant_paused: dict | None = None
        self.foreign: list[str] = []

    def plant_flags(self) -> list[str]:
        """The plant's command-line flags for what is asked at the start."""
        return (["--pace", repr(self.pace)] if self.pace is not None else []) + \
            (["--start-paused"] if self.paused_asked else [])

    def on_ready(self, stats: dict) -> None:
        """The plant's "ready" says its own pace (one started by hand may have been given another)."""
        pace = (stats or {}).get("pace")
        if pace is None or (type(pace) is float and math.isfinite(pace) and pace > 0):
            self.pace = pace
            if self.display is not None:
                self.display.set_pace(pace)

    def on_key(self, ch: str, rate: float | None, last_k: int) -> bool:
        """A key pressed on the terminal; ``rate`` how fast the run goes now, × real time.
        True if a control was sent (the watchdog's clock restarts)."""
        from orchestrator.run.console import actions_for_key

        sent = False
        for cmd, value in actions_for_key(ch, paused=self.paused_asked, pace=self.pace, rate=rate, dt_s=self.dt_s):
            sent = self.send(cmd, value, last_k) or sent
        return sent

    def send(self, cmd: str, value=None, last_k: int = 0) -> bool:
        """A control to the plant, with the next sequence number; what it asks for is what
        the watchdog then expects.  True if it went out."""
        if self.publisher is None:
            return False
        rounds = value if cmd == "step" else None
        pace = value if cmd == "pace" else None
        try:
            payload = wire.encode_control(cmd, run=self.run_id, seq=self.seq + 1, k=max(last_k, 0), rounds=rounds,
                                          pace=pace)
        except (wire.WireError, TypeError, ValueError) as exc:
            self.log_line("orchestrator", "warning", f"control {cmd} {value!r} not sent: {exc}")
            return False
        self.seq += 1
        self.sent[self.seq] = cmd
        if len(self.sent) > MAX_CONTROLS_KEPT:
            del self.sent[next(iter(self.sent))]
        try:
            self.publisher.put(payload)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError; the run goes on
            self.log_line("orchestrator", "warning", f"control {cmd} not sent: {exc}")
            return False
        if cmd in ("pause", "step"):
            self.paused_asked = True
        elif cmd == "resume":
            self.paused_asked = False
        else:
            self.pace = pace
            if self.display is not None:
                self.display.set_pace(pace)
        what = {"step": f"step {value} round{'s' if value != 1 else ''}",
                "pace": f"pace {pace_text(pace)}"}.get(cmd, cmd)
        self.log_line("orchestrator", "info", f"asked the plant to {what} (control {self.seq})")
        return True

    def on_plant(self, st: dict) -> None:
        """The plant says it paused, resumed or changed its pace, and which control did it."""
        by = st.get("control")
        seq = by.get("seq") if isinstance(by, dict) else None
        cmd = by.get("cmd") if isinstance(by, dict) else None
        k = st.get("k") if type(st.get("k")) is int else None
        ours = (type(seq) is int and self.sent.get(seq) == cmd) or (cmd == "start" and seq == 0)
        if cmd == "start" and not self.keys_active() and not self.paused_asked:
            ours = False  # started paused by hand, and this orchestrator reads no keys that could resume it
        if "paused" in st:
            paused = st.get("paused") is True
            if paused:
                self.plant_paused = {"k": k, "control": by, "ours": ours}
                if ours and cmd == "start":
                    self.paused_asked = True  # a plant started paused by hand: the keys resume it
            else:
                self.plant_paused = None
            if self.display is not None:
                step = st.get("step")
                self.display.paused(k if paused else None, step if type(step) is int and step > 0 else 0)
        if "pace" in st and isinstance(st.get("pace"), (int, float, type(None))) and self.display is not None:
            self.display.set_pace(st.get("pace"))
        if not ours and by is not None:
            what = (f"paused at round {k}" if st.get("paused") is True else f"resumed at round {k}" if "paused" in st
                    else f"set to pace {pace_text(st.get('pace'))} from round {k}")
            how = ("started paused (--start-paused by hand) and this orchestrator reads no keys to resume it "
                   "(stdin/stdout not a terminal)" if cmd == "start" else
                   f"by a control this orchestrator did not send (control {str(seq)[:20]}, {str(cmd)[:16]!r})")
            text = f"the plant says it was {what} {how}"
            if len(self.foreign) < MAX_FOREIGN:
                self.foreign.append(text)
            self.log_line("orchestrator", "warning", text + (" — another process publishes as the orchestrator "
                                                               "(nothing authenticates senders with --security off)"
                                                               if cmd != "start" else ""))

    def paced_round_s(self) -> float:
        """A paced round's own time (0 unpaced): the watchdog allows it too."""
        return self.dt_s / self.pace if self.pace is not None else 0.0

    def hold_cause(self) -> str | None:
        """Why the plant holds its rounds, when it says it is paused and not as asked."""
        held = self.plant_paused
        if held is None:
            return None
        by = held.get("control") or {}
        if by.get("cmd") == "start" and not held["ours"]:
            return (f"the plant says it was started paused at round {held['k']} (--start-paused by hand) and "
                    "this orchestrator reads no keys to resume it (stdin/stdout not a terminal)")
        if not held["ours"]:
            return (f"the plant says it was paused at round {held['k']} by a control this orchestrator did not "
                    f"send (control {str(by.get('seq'))[:20]}, {str(by.get('cmd'))[:16]!r}: with --security off "
                    "anyone may publish as the orchestrator)")
        return (f"the plant says it is paused at round {held['k']}, and the resume this orchestrator sent "
                "was not taken" + (f" ({self.foreign[-1]})" if self.foreign else ""))
