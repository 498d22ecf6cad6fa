"""zflock's errors and exit statuses, in one place; this module imports nothing.

Every error zflock raises on purpose derives from ``ZflockError``, so a caller catches them
all by one name, and from the built-in exception of its kind, so a caller also catches
them as it would Python's own (a bad value is a ``ValueError``):

    ZflockError
    ├── UsageError (ValueError)      bad input a user can fix: a field, a parameter, a path
    ├── RunError (RuntimeError)      a run that cannot start or go on (a peer lost, a viewer
    │                                not there, a full disk)
    └── ProtocolError (ValueError)   a message that breaks the wire protocol

A message names what the caller gave: a Python parameter (``log_every = 0``) from the
API, a scenario field (``law.alpha``) from a scenario; the command line turns a
parameter into its flag (``--log-every 0``) through ``flag_of`` and an error into its exit
status through ``exit_status``, one way for every command.  The convention it relies on:
an error about a parameter starts with ``param = value: reason`` or ``param: reason``
(``ZflockError.about`` writes them), and names any other parameter as a keyword argument
would (``pass overwrite=True``), so that the one line ``zflock`` prints can say
``--out DIR: ...`` and ``pass --overwrite`` instead.

Not errors, and so not ZflockErrors: the exceptions that carry a stop through the stack,
each caught where it ends — ``zflock.api.RunInterrupted`` (a ``KeyboardInterrupt``:
Ctrl-C or SIGTERM during a run), ``zflock.net.roleproc.Stopped`` (a role process's stop
signal) and ``plant.process.Abort`` (the plant's round loop ending a run it reports as
failed; it never leaves the plant).
"""
from __future__ import annotations

# --------------------------------------------------------------------------- exit statuses

EXIT_OK = 0
EXIT_FAILED = 1  # a run that failed mid-way (after writing what it logged); a role process that aborted
EXIT_USAGE = 2  # an error a user can fix, printed as one line
EXIT_PEER_LOST = 3  # a role process whose plant vanished
EXIT_INTERNAL = 70  # an internal error (a bug): EX_SOFTWARE (sysexits.h)
EXIT_SIGINT = 130  # 128 + the signal, as shells do
EXIT_SIGTERM = 143

EXIT_STATUSES = {
    EXIT_OK: "done",
    EXIT_FAILED: "a run that failed (after writing what it logged), or check --strict on a broken assumption",
    EXIT_USAGE: "an error a user can fix (a bad field, argument or path, a busy port, a full disk): one line",
    EXIT_PEER_LOST: "a role process whose plant vanished",
    EXIT_INTERNAL: "an internal error (a bug): one line naming the file its traceback was written to",
    EXIT_SIGINT: "interrupted by Ctrl-C (SIGINT)",
    EXIT_SIGTERM: "interrupted by SIGTERM",
}


# --------------------------------------------------------------------------- the hierarchy


_NO_VALUE = object()


class ZflockError(Exception):
    """The base of every error zflock raises on purpose.  ``param``: the Python parameter
    (or scenario field) the error is about, when there is one; ``value``: the value given
    for it, when the message shows one."""

    param: str | None = None
    value = None

    def __init__(self, *args, param: str | None = None, value=None):
        super().__init__(*args)
        if param is not None:
            self.param = param
        if value is not None:
            self.value = value

    @classmethod
    def about(cls, param: str, reason: str, value=_NO_VALUE):
        """This error about ``param``: ``"log_every = 0: need ..."`` with a ``value``,
        ``"run_id: ..."`` without (the form the command line maps to the flag)."""
        if value is _NO_VALUE:
            return cls(f"{param}: {reason}", param=param)
        return cls(f"{param} = {value!r}: {reason}", param=param, value=value)


class UsageError(ZflockError, ValueError):
    """Bad input a user can fix (a field, a parameter, a path): one line, exit status 2."""


CliError = UsageError
"""``zflock.CliError``, the name of the usage error before this module (then a class of the
command line's own): kept, as the same class, for code that catches it."""


class RunError(ZflockError, RuntimeError):
    """A run that cannot start or go on for a reason outside the input (a peer lost, a
    viewer not listening, a full disk); the command line prints it as one line."""


class ProtocolError(ZflockError, ValueError):
    """A message that breaks the wire protocol (bad type, shape, run, round, size)."""


# --------------------------------------------------------------------------- the command line's view

FLAGS = {
    "log_every": "--log-every",
    "run_id": "--run-id",
    "out": "--out",
    "rerun": "--rerun",
    "pace": "--pace",
    "start_paused": "--start-paused",
    "focus": "--focus",
    "outages": "--outages",
    "duration_s": "--duration",
    "dt_s": "--dt",
    "overrides": "--set",
    "mode": "--inproc",
    "workers": "--workers",
    "seeds": "--seeds",
    "scheduler": "--scheduler",
    "grid": "--grid",
    "plot": "--plot",
    "overwrite": "--overwrite",
    "disk_check": "--no-disk-check",
    "figures": "--no-figures",
    "keep_runs": "--keep-runs",
    "cluster": "--cluster",
    "place": "--place",
}
"""A Python parameter of zflock.load / zflock.run / zflock.sweep -> the flag of ``zflock
run`` / ``sweep`` that sets it."""

SWITCHES = {"overwrite": True, "start_paused": True, "disk_check": False, "figures": False, "keep_runs": True,
            "mode": "inproc"}
"""The parameters whose flag takes no value, and the value the flag means
(``disk_check=False`` is ``--no-disk-check``)."""


def flag_of(param: str | None) -> str | None:
    return FLAGS.get(param) if param else None


def exit_status(exc: BaseException) -> int:
    """The exit status of a command that ends with ``exc``: 128 + the signal for an
    interrupt (``RunInterrupted.signal``; Ctrl-C without one), 2 for a ZflockError, 70 for
    anything else (a bug)."""
    if isinstance(exc, KeyboardInterrupt):
        signum = getattr(exc, "signal", None)
        return 128 + signum if isinstance(signum, int) and signum > 0 else EXIT_SIGINT
    if isinstance(exc, ZflockError):
        return EXIT_USAGE
    return EXIT_INTERNAL
