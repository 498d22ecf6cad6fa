"""Zenoh key expressions of one run — the only place they are spelled.

Everything a run sends lives under ``zflock/<run_id>/``, so concurrent runs (and tests)
never see each other's traffic:

    meas/<i>            plant → follower i        Measurement of round k
    ctrl/<i>            follower i → plant        AgentOutput of round k
    leader/req          plant → leader            the round whose leader state is wanted
    leader/state        leader → plant            LeaderState
    telemetry           plant → orchestrator      batches of log records (zflock/core/record.py)
    event/<name>        process <name> → orch.    text events: log lines, ready, abort, ...
                                                  (the key names the sender: access control
                                                  lets <name> alone publish there, so the
                                                  receiver takes the sender from the key)
    event/orchestrator  orchestrator → plant      "stop"
    control/plant       orchestrator → plant      pause, resume, step, pace (wire "control")
    alive/<role>/<id>   liveliness tokens          readiness (declared once ready) and death
    wake/<role>/<id>    never crosses the wire    a process waking its own receive loop

Process names (the ``from`` field of every message, the log file names, what a failure
names): ``plant``, ``leader``, ``agent-<i>``, ``orchestrator``; as liveliness keys they are
``alive/plant/0``, ``alive/leader/0``, ``alive/agent/<i>``, ``alive/orchestrator/0``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from zflock.errors import UsageError

ROOT = "zflock"
ROLES = ("plant", "leader", "agent", "orchestrator")
_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")


class KeyExprError(UsageError):
    """A run id, process name or key expression that zflock cannot use."""


def check_run_id(run_id: str) -> str:
    """A run id is 1-128 characters of letters, digits, ``_ . -`` (starting with a letter
    or digit): one key chunk with no Zenoh wildcard or separator in it."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id) or ".." in run_id:
        raise KeyExprError(
            f"run id {run_id!r} is not usable: use 1-128 letters, digits, '_', '.', '-' "
            "(starting with a letter or digit)"
        )
    return run_id


def process_name(role: str, ident: int = 0) -> str:
    """``plant`` / ``leader`` / ``orchestrator`` / ``agent-<i>``."""
    if role not in ROLES:
        raise KeyExprError(f"unknown role {role!r} (roles: {', '.join(ROLES)})")
    return f"agent-{int(ident)}" if role == "agent" else role


def run_processes(n_followers: int) -> list[str]:
    """The processes of a run of ``n_followers`` followers besides the orchestrator, in
    start order: ``plant``, ``leader``, ``agent-1`` … ``agent-N``."""
    return ["plant", "leader"] + [process_name("agent", i) for i in range(1, int(n_followers) + 1)]


def parse_process_name(name: str) -> tuple[str, int]:
    """Inverse of ``process_name``: ``agent-3`` → ("agent", 3), ``plant`` → ("plant", 0)."""
    if name.startswith("agent-") and name[6:].isdigit() and int(name[6:]) >= 1:
        return "agent", int(name[6:])
    if name in ROLES and name != "agent":
        return name, 0
    raise KeyExprError(f"unknown process name {name!r}")


@dataclass(frozen=True)
class RunKeys:
    """All key expressions of run ``run_id``."""

    run_id: str

    def __post_init__(self) -> None:
        check_run_id(self.run_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    # --- data
    def meas(self, i: int) -> str:
        return f"{self.prefix}/meas/{int(i)}"

    def ctrl(self, i: int) -> str:
        return f"{self.prefix}/ctrl/{int(i)}"

    @property
    def leader_req(self) -> str:
        return f"{self.prefix}/leader/req"

    @property
    def leader_state(self) -> str:
        return f"{self.prefix}/leader/state"

    @property
    def telemetry(self) -> str:
        return f"{self.prefix}/telemetry"

    @property
    def control(self) -> str:
        """The orchestrator's pause / resume / step / pace controls to the plant."""
        return f"{self.prefix}/control/plant"

    def event(self, name: str) -> str:
        """Where process ``name`` (``plant``, ``agent-3``, ...) publishes its events."""
        if process_name(*parse_process_name(name)) != name:
            raise KeyExprError(f"process name {name!r} is not in its canonical spelling")
        return f"{self.prefix}/event/{name}"

    @property
    def event_all(self) -> str:
        """Every process's events (the orchestrator's subscription)."""
        return f"{self.prefix}/event/*"

    def name_of_event(self, key: str) -> str | None:
        """The sender named by an event key of this run (in its one canonical spelling),
        or None if it is not one."""
        head = f"{self.prefix}/event/"
        if not key.startswith(head):
            return None
        name = key[len(head):]
        try:
            return name if process_name(*parse_process_name(name)) == name else None
        except KeyExprError:
            return None

    @property
    def everything(self) -> str:
        """Every key of the run (the floor's hub subscribes to it; the plant subscribes only to
        the keys addressed to it)."""
        return f"{self.prefix}/**"

    # --- liveliness
    def alive(self, role: str, ident: int = 0) -> str:
        process_name(role, ident)
        return f"{self.prefix}/alive/{role}/{int(ident)}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def alive_of(self, name: str) -> str:
        """Liveliness key of process ``name`` (``agent-3`` → ``.../alive/agent/3``)."""
        role, ident = parse_process_name(name)
        return self.alive(role, ident)

    def name_of_alive(self, key: str) -> str | None:
        """Process name for a liveliness key of this run, or None if it is not one."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        if len(parts) != 2 or parts[0] not in ROLES or not parts[1].isdigit():
            return None
        role, ident = parts[0], int(parts[1])
        if role == "agent":
            return f"agent-{ident}" if ident >= 1 else None
        return role if ident == 0 else None

    # --- local wake-ups
    def wake(self, role: str, ident: int = 0) -> str:
        process_name(role, ident)
        return f"{self.prefix}/wake/{role}/{int(ident)}"

    # --- parsing what arrived
    @staticmethod
    def index_of(rel: str, kind: str) -> int | None:
        """For ``rel = "ctrl/3"`` and ``kind = "ctrl"`` → 3; None if it does not parse."""
        head = kind + "/"
        if not rel.startswith(head):
            return None
        tail = rel[len(head):]
        if not tail.isdigit() or len(tail) > 9:
            return None
        return int(tail)
