"""Command-line flags of the role processes (plant, leader, agent) and of Zenoh, in one
place, importing nothing heavy: ``zflock --help`` works, and a missing dependency is
reported as one line when a command runs, not as a traceback while the parser is built."""
from __future__ import annotations

import argparse
from pathlib import Path

ROLE_HELP = {
    "plant": "The plant of a zflock run (the hub: it listens, the others connect).",
    "leader": "The leader of a zflock run, as its own process.",
    "agent": "Follower i of a zflock run, as its own process.",
}


def add_zenoh_arguments(parser: argparse.ArgumentParser, listen_help: str | None = None) -> None:
    """The transport flags every zflock role takes (see zflock/net/transport.py)."""
    g = parser.add_argument_group("Zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=listen_help or "endpoint to listen on, e.g. tls/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tls/10.0.0.5:7447 (repeatable)")
    add_security_argument(g)
    g.add_argument("--tls-dir", type=Path, default=None, metavar="DIR",
                   help="this process's certificate bundle: ca.pem, NAME.pem and NAME.key (NAME = plant, leader, "
                        "agent-I), as `zflock run --external NAME` writes it")
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="your own Zenoh configuration (JSON5): endpoints, TLS, access control; its settings win")
    g.add_argument("--zenoh-plain", action="store_true",
                   help="do not apply zflock's latency tuning (lowlatency transport, QoS off, handover runtime)")


def add_security_argument(group) -> None:
    group.add_argument("--security", choices=("on", "off"), default="on",
                       help="on (default): mutual TLS with certificates of the run's own CA and per-role access "
                            "control, tls/ endpoints only; off: plain tcp, anyone who reaches a port may join")


def add_role_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """Flags of ``zflock plant|leader|agent`` and ``python -m plant|leader|agent``."""
    parser.description = ROLE_HELP[role]
    parser.set_defaults(role=role)
    parser.add_argument("--run", "--run-id", dest="run_id", required=True,
                        help="the run id shared by every process of the run")
    parser.add_argument("--scenario", required=True,
                        help="scenario file (the run directory's scenario.toml) or shipped name")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="scenario override (must match the other processes': the digest is checked)")
    if role == "agent":
        parser.add_argument("--id", type=int, required=True, help="follower id, 1..n")
    if role == "plant":
        parser.add_argument("--no-collector", dest="collector", action="store_false",
                            help="start without an orchestrator collecting telemetry (records are then not kept)")
        add_pace_arguments(parser)
    parser.add_argument("--startup-timeout", type=float, default=None, metavar="S",
                        help="give up when the others are not ready after S seconds "
                             "(default: scenario runtime.startup_timeout_s)")
    add_zenoh_arguments(parser)


def add_pace_arguments(parser: argparse.ArgumentParser) -> None:
    """``--pace X`` and ``--start-paused``: of ``zflock run`` and of the plant, which the
    orchestrator passes them to (zflock/core/pacing.py; checked where they are used, so a
    bad value is one line naming the flag)."""
    parser.add_argument("--pace", default=None, metavar="X",
                        help="run at X times real time (1 = real time, 0.5 = half speed; default: as fast as it "
                             "goes); the numbers are the same")
    parser.add_argument("--start-paused", action="store_true",
                        help="start paused at round 0 (on a terminal: space resumes, n steps one round)")


def parse_pace(text) -> float | None:
    """``--pace``'s value: None, or a finite number > 0; a UsageError (a ValueError) naming
    the flag and the value as typed."""
    import math

    from zflock.errors import UsageError

    if text is None:
        return None
    try:
        x = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"--pace {text}: expected a number > 0 (1 = real time, 2 = twice as fast)") from None
    if not math.isfinite(x) or x <= 0.0:
        raise UsageError(f"--pace {text}: must be a finite number > 0 (1 = real time, 2 = twice as fast)")
    return x


def add_rejoin_argument(ap) -> None:
    """``--rejoin`` of a follower (``zflock agent``, ``python -m agent``): agent/process.py."""
    ap.add_argument("--rejoin", action="store_true",
                    help="join a run under way as a follower the plant has lost (runtime.on_follower_loss = drift "
                         "or restart): a fresh controller from the round the plant takes it back at")
