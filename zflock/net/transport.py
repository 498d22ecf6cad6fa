"""Zenoh sessions for zflock processes: configuration, clear errors, readiness, wake-ups.

Configuration (``session_config``): a peer session on the given endpoints with multicast
and gossip scouting off (no router, no discovery beyond the endpoints named), connecting
with ``exit_on_failure`` so a dead endpoint is an error rather than a silently
unconnected session (within ``connect_timeout_ms``: 10 s, and for a role process its
start-up timeout if longer, zflock/net/roleproc.py ``load_role_inputs``), and — unless
``tuned=False`` — the fastest settings measured on this machine (shared/notes/zenoh.md):
``transport.unicast.lowlatency = true``,
``transport.unicast.qos.enabled = false`` and the ``ZENOH_RUNTIME`` handover
environment (``RUNTIME_ENV``).  A listening process of a run with N followers accepts up
to N + ``ACCEPT_MARGIN`` links in handshake at once (``accept_pending``).
Zenoh's lowlatency transport does not fragment: a message
larger than a batch is lost silently, so zflock's wire keeps every message under
``zflock.net.wire.MAX_MESSAGE_BYTES`` and splits telemetry into parts.

A user's own Zenoh file (``--zenoh-config FILE``, JSON5) is the base: its settings win
(TLS, access control, authentication, its own endpoints); zflock fills in only what the
file leaves unset (mode, scouting, connect behaviour), adds the endpoints given on the
command line, and applies the tuning only where the file keeps Zenoh's defaults.  The
file's listen endpoints serve the plant and the orchestrator; the leader and the followers
only connect (plus any --listen of their own), so one file can be given to every process.

Security (``tls_dir``, zflock/net/security.py): with a certificate bundle every endpoint
is ``tls/`` (a ``tcp/`` one is refused with a one-line error, and the link protocols are
limited to TLS, so no plaintext listener can exist), mutual TLS is on with this process's
certificate for both listening and dialling, and the process's own ``access_control``
config (default deny, generated from its ``Identity``) is installed.  The user's file
wins here too: TLS keys or an ``access_control`` section it sets are kept as they are.
Without a bundle (``--security off``) the session is plain tcp, as before.

Readiness (``Readiness``): liveliness tokens of other processes and the matching status
of this process's publishers, both delivered by Zenoh callbacks into one condition
variable, waited on with a deadline — never by sleeping.

Wake-ups (``Waker``): ``Handler.recv()`` has no timeout, so a process that must react to
something other than a message (a watchdog deadline, a vanished liveliness token) puts a
private nonce on a key its own subscriber matches, with ``allowed_destination =
SESSION_LOCAL``: it never leaves the process, and the receive loop re-checks its flags.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import zenoh

from zflock.net.keys import KeyExprError, RunKeys, process_name
from zflock.net.ports import free_port as free_port  # (re-exported: the endpoints are built here)
from zflock.net.security import Identity, SecurityError, access_control, tls_config, tls_files
from zflock.errors import RunError

RUNTIME_ENV = {
    "ZENOH_RUNTIME": "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))"
}
"""Environment for every zflock process (set before its first session opens)."""

CONNECT_TIMEOUT_MS = 10_000
ACCEPT_MARGIN = 16
"""A listener of a run with N followers handshakes up to N + ACCEPT_MARGIN links at once
(``transport.unicast.accept_pending``; Zenoh's default, 100, closes any link beyond it
without a word, and the peer retries a second or more later: 256 followers started
together dial the plant and the orchestrator within the same second)."""


class TransportError(RunError):
    """A Zenoh session could not be configured or opened; the text is one clear line."""


@dataclass(frozen=True)
class ZenohOptions:
    """How one process reaches the others."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    tuned: bool = True
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS
    file_listen: bool = True  # use the config file's listen endpoints when --listen is absent
    tls_dir: Path | None = None  # the certificate bundle (security.py); None: --security off, plain tcp
    identity: Identity | None = None  # who this process is (its certificate files and its access control)
    accept_pending: int | None = None  # links a listener handshakes at once (None: from identity, see session_config)

    @property
    def secure(self) -> bool:
        return self.tls_dir is not None

    @property
    def scheme(self) -> str:
        """The link protocol of this process's endpoints."""
        return "tls" if self.secure else "tcp"

    def with_endpoints(self, listen: Iterable[str] = (), connect: Iterable[str] = ()) -> "ZenohOptions":
        return dataclasses.replace(self, listen=tuple(self.listen) + tuple(listen),
                                   connect=tuple(self.connect) + tuple(c for c in connect if c not in self.connect))

    def connecting_only(self) -> "ZenohOptions":
        """The same, but listening only on ``listen`` (never on the file's endpoints): the
        leader and the followers connect, so one file can serve every process."""
        return dataclasses.replace(self, file_listen=False)

    def tuning_args(self) -> list[str]:
        """``--zenoh-config`` / ``--zenoh-plain``, as every zflock command takes them."""
        out: list[str] = []
        if self.config_file is not None:
            out += ["--zenoh-config", str(self.config_file)]
        if not self.tuned:
            out += ["--zenoh-plain"]
        return out

    def cli_args(self, endpoints: bool = True) -> list[str]:
        """The command-line flags that give a child role process these options (without
        ``--listen`` / ``--connect`` if not ``endpoints``): the bundle's path (never a
        key), or ``--security off``."""
        out: list[str] = []
        for e in self.listen if endpoints else ():
            out += ["--listen", e]
        for e in self.connect if endpoints else ():
            out += ["--connect", e]
        out += self.tuning_args()
        out += ["--tls-dir", str(self.tls_dir)] if self.secure else ["--security", "off"]
        return out


def role_identity(ns: argparse.Namespace, n_followers: int) -> Identity:
    """The identity of the role process ``ns`` describes (``zflock plant|leader|agent``)."""
    try:
        return Identity(process_name(ns.role, getattr(ns, "id", 0) or 0), ns.run_id, int(n_followers))
    except KeyExprError as exc:
        raise TransportError(str(exc)) from None


def options_from_args(ns: argparse.Namespace, identity: Identity | None = None) -> ZenohOptions:
    """Options from the Zenoh flags (zflock/net/cliargs.py).  With ``identity`` (a process
    that opens its own session) and ``--security on`` (the default) the flags must name a
    bundle holding its certificate (``--tls-dir``); without ``identity`` (``zflock run``)
    the run makes its own credentials and ``--tls-dir`` is not read."""
    cfg = getattr(ns, "zenoh_config", None)
    if cfg is not None and not Path(cfg).is_file():
        raise TransportError(f"--zenoh-config {cfg}: no such file")
    tls_dir = getattr(ns, "tls_dir", None)
    secure = getattr(ns, "security", "on") == "on"
    if identity is not None and secure and tls_dir is None:  # (the bundle's files are read at open_session)
        raise TransportError(f"no certificate for {identity.name}: give --tls-dir DIR (the bundle "
                             f"`zflock run --external {identity.name}` writes) or --security off")
    elif tls_dir is not None and not secure:
        raise TransportError("--tls-dir and --security off contradict each other: give one of them")
    return ZenohOptions(
        listen=tuple(getattr(ns, "listen", None) or ()),
        connect=tuple(getattr(ns, "connect", None) or ()),
        config_file=Path(cfg).resolve() if cfg is not None else None,
        tuned=not getattr(ns, "zenoh_plain", False),
        tls_dir=Path(tls_dir).resolve() if identity is not None and secure else None,
        identity=identity,
    )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    # Zenoh appends " at /path/to/file.rs:LINE." to its errors: keep only the message
    cut = text.find(" at /")
    return text[:cut].rstrip(". ") if cut > 0 else text


def _get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def _set(cfg: zenoh.Config, key: str, value) -> None:
    cfg.insert_json5(key, json.dumps(value))


def session_config(opts: ZenohOptions) -> zenoh.Config:
    """The ``zenoh.Config`` for ``opts`` (see the module docstring for the rules).

    Without a user's file every setting is Zenoh's default but ours, so the config is
    written as one JSON text and parsed once (``_own_config``); with a file, each of our
    settings is applied where the file leaves Zenoh's default (``_onto_file``).  The two
    give the same config for the same options (tests/test_transport_config.py)."""
    if opts.config_file is None:
        return _own_config(opts)
    try:
        cfg = zenoh.Config.from_file(str(opts.config_file))
    except zenoh.ZError as exc:
        raise TransportError(f"Zenoh config {opts.config_file}: {_first_line(exc)}") from None
    return _onto_file(cfg, opts)


@functools.lru_cache(maxsize=1)
def zenoh_defaults() -> dict:
    """The Zenoh defaults ``_own_config`` needs, read once per process (the fork server
    reads them before it forks: zflock/net/roleproc.py ``preload_role_inputs``)."""
    default = zenoh.Config()
    return {"accept_pending": _get(default, "transport/unicast/accept_pending")}


def _own_config(opts: ZenohOptions) -> zenoh.Config:
    """``_onto_file(zenoh.Config(), opts)``, as one JSON text parsed once: a follower's
    config took ≈ 50 reads and writes of single keys on two fresh ``zenoh.Config()``
    objects (≈ 0.5–1 ms of a fresh process's CPU), its access control's parse apart."""
    listen, connect = list(opts.listen), list(opts.connect)
    files = _tls_files(opts) if opts.secure else None
    _check_endpoints(opts, listen, connect)
    transport: dict = {}
    settings: dict = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                      "listen": {"endpoints": listen}, "connect": {"endpoints": connect}, "transport": transport}
    if connect:
        settings["connect"].update(exit_on_failure=True, timeout_ms=int(opts.connect_timeout_ms))
    unicast = transport.setdefault("unicast", {})
    pending = _accept_pending(opts)
    if listen and pending is not None and pending > zenoh_defaults()["accept_pending"]:
        unicast["accept_pending"] = int(pending)
    if opts.tuned:
        unicast.update(lowlatency=True, qos={"enabled": False})
    if opts.secure:
        transport["link"] = {"protocols": ["tls"], "tls": tls_config(files)}
    try:
        cfg = zenoh.Config.from_json5(json.dumps(settings, separators=(",", ":")))
        if opts.secure:
            cfg.insert_json5("access_control", _access_control_json(opts.identity))
    except zenoh.ZError as exc:
        raise TransportError(f"Zenoh configuration: {_first_line(exc)}") from None
    return cfg


def _accept_pending(opts: ZenohOptions) -> int | None:
    """Links a listener of these options handshakes at once (``ACCEPT_MARGIN``)."""
    if opts.accept_pending is None and opts.identity is not None:
        return opts.identity.n_followers + ACCEPT_MARGIN
    return opts.accept_pending


def _onto_file(cfg: zenoh.Config, opts: ZenohOptions) -> zenoh.Config:
    """Our settings onto a user's file ``cfg``, each where the file has Zenoh's default."""
    default = zenoh.Config()
    try:
        if _get(cfg, "mode") is None:
            _set(cfg, "mode", "peer")
        for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
            if _get(cfg, key) is None:
                _set(cfg, key, False)
        user_listen = _get(cfg, "listen/endpoints")
        if opts.listen:
            _set(cfg, "listen/endpoints", list(opts.listen))
        elif user_listen == _get(default, "listen/endpoints") or not opts.file_listen:
            _set(cfg, "listen/endpoints", [])  # a process listens only where it is told to
        connect = _get(cfg, "connect/endpoints") or []
        if isinstance(connect, dict):  # per-mode map in the user's file: leave it alone
            if opts.connect:
                raise TransportError("--connect cannot be combined with a per-mode connect map in --zenoh-config")
        else:
            connect = list(connect) + [e for e in opts.connect if e not in connect]
            _set(cfg, "connect/endpoints", connect)
        if connect:
            if _get(cfg, "connect/exit_on_failure") is None:
                _set(cfg, "connect/exit_on_failure", True)
            if _get(cfg, "connect/timeout_ms") is None:
                _set(cfg, "connect/timeout_ms", int(opts.connect_timeout_ms))
        pending = _accept_pending(opts)
        default_pending = _get(default, "transport/unicast/accept_pending")
        if (_get(cfg, "listen/endpoints") and pending is not None and pending > default_pending
                and _get(cfg, "transport/unicast/accept_pending") == default_pending):
            _set(cfg, "transport/unicast/accept_pending", int(pending))
        if opts.tuned:
            for key, value in (("transport/unicast/lowlatency", True), ("transport/unicast/qos/enabled", False)):
                if _get(cfg, key) == _get(default, key):
                    _set(cfg, key, value)
        if opts.secure:
            _secure(cfg, default, opts)
    except zenoh.ZError as exc:
        raise TransportError(f"Zenoh configuration: {_first_line(exc)}") from None
    return cfg


def _tls_files(opts: ZenohOptions):
    if opts.identity is None:
        raise TransportError("a secured session needs the identity of its process")
    try:
        return tls_files(opts.tls_dir, opts.identity.name)
    except SecurityError as exc:
        raise TransportError(str(exc)) from None


def _check_endpoints(opts: ZenohOptions, listen, connect) -> None:
    """With security on, every endpoint is TLS."""
    if not opts.secure:
        return
    for what, eps in (("listen", listen), ("connect", connect)):
        for ep in (eps if isinstance(eps, list) else []):
            if not str(ep).startswith("tls/"):
                raise TransportError(f"{what} endpoint {ep}: with security on (the default) every endpoint "
                                     f"is tls/HOST:PORT (or run every process with --security off)")


def _secure(cfg: zenoh.Config, default: zenoh.Config, opts: ZenohOptions) -> None:
    """Mutual TLS with the bundle's files, TLS links only, and this process's access
    control — each where the user's file has not set it (module docstring)."""
    files = _tls_files(opts)
    for key, value in tls_config(files).items():
        if _get(cfg, f"transport/link/tls/{key}") == _get(default, f"transport/link/tls/{key}"):
            _set(cfg, f"transport/link/tls/{key}", value)
    if _get(cfg, "transport/link/protocols") is None:
        _set(cfg, "transport/link/protocols", ["tls"])
    _check_endpoints(opts, _get(cfg, "listen/endpoints"), _get(cfg, "connect/endpoints"))
    if _get(cfg, "access_control") == _get(default, "access_control"):
        cfg.insert_json5("access_control", _access_control_json(opts.identity))


@functools.lru_cache(maxsize=4)
def _access_control_json(identity: Identity) -> str:
    """``access_control(identity)`` as the JSON text Zenoh parses, made once per process
    (the plant opens two sessions with it)."""
    return json.dumps(access_control(identity), separators=(",", ":"))


def apply_runtime_env(opts: ZenohOptions) -> None:
    """Set the handover runtime for this process (before its first session), unless the
    user has set ``ZENOH_RUNTIME`` or asked for plain Zenoh."""
    if opts.tuned:
        for k, v in RUNTIME_ENV.items():
            os.environ.setdefault(k, v)


def child_env(opts: ZenohOptions, base: dict | None = None) -> dict:
    """Environment for a child zflock process: the runtime tuning, and this source tree
    on PYTHONPATH so ``python -m agent`` works without installing the package."""
    env = dict(os.environ if base is None else base)
    root = str(Path(__file__).resolve().parents[2])
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if root not in parts:
        env["PYTHONPATH"] = os.pathsep.join([root] + parts)
    if opts.tuned:
        for k, v in RUNTIME_ENV.items():
            env.setdefault(k, v)
    return env


_gate_fd: int | None = None
"""The read end of the fork server's gate, in a child of a held batch (``hold_first_session``)."""


def hold_first_session(gate_fd: int) -> None:
    """In a child of the fork server's held batch (orchestrator/run/forkserver.py): this
    process's first session opens only once the batch is released (EOF on ``gate_fd``).
    Everything before — its flags, scenario, controller, session config and access
    control, ≈ 9 ms of CPU a follower — runs while the server is still forking, on the
    core the forks leave free; the Zenoh links, which need the others, wait."""
    global _gate_fd
    _gate_fd = gate_fd


def _released() -> None:
    """Wait at the gate, once (``hold_first_session``)."""
    global _gate_fd
    fd, _gate_fd = _gate_fd, None
    if fd is not None:
        try:
            os.read(fd, 1)  # EOF: released (or the server is gone: then the session fails to connect)
        finally:
            os.close(fd)


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open the session, turning Zenoh's errors into one-line ``TransportError``s."""
    apply_runtime_env(opts)
    cfg = session_config(opts)
    _released()
    try:
        return zenoh.open(cfg)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 - ZError, or a Rust panic (e.g. a bad ZENOH_RUNTIME)
        msg = _first_line(exc)
        if "Address already in use" in str(exc):
            msg = f"cannot listen on {', '.join(opts.listen) or 'the configured endpoint'}: address already in use"
        elif "Unable to connect" in str(exc):
            msg = (f"cannot connect to {', '.join(opts.connect) or 'the configured endpoints'} "
                   f"within {opts.connect_timeout_ms / 1000:g} s (is the listening process up?"
                   + (" is the certificate bundle of this run?)" if opts.secure else ")"))
        elif "RuntimeParam" in str(exc) or "ZENOH_RUNTIME" in str(exc):
            msg = f"the ZENOH_RUNTIME environment variable is not valid: {os.environ.get('ZENOH_RUNTIME')!r}"
        elif not isinstance(exc, zenoh.ZError):
            msg = f"Zenoh failed to open a session: {msg}"
        raise TransportError(msg) from None


def loopback(port: int, scheme: str = "tcp") -> str:
    """``tcp/127.0.0.1:PORT`` (or ``tls/...``)."""
    return f"{scheme}/127.0.0.1:{int(port)}"


# ----------------------------------------------------------------------------- readiness


class Readiness:
    """Which processes of the run are alive (liveliness tokens) and whether this
    process's publishers are matched, behind one condition variable.

    ``on_leave(name)`` / ``on_join(name)`` run on Zenoh's callback thread."""

    def __init__(self, session: zenoh.Session, keys: RunKeys,
                 on_join: Callable[[str], None] | None = None,
                 on_leave: Callable[[str], None] | None = None):
        self.keys = keys
        self.cond = threading.Condition()
        self.present: set[str] = set()
        self._on_join = on_join
        self._on_leave = on_leave
        self._listeners: list = []
        self._sub = session.liveliness().declare_subscriber(keys.alive_all, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = self.keys.name_of_alive(str(sample.key_expr))
        if name is None:
            return
        put = sample.kind == zenoh.SampleKind.PUT
        with self.cond:
            if put:
                self.present.add(name)
            else:
                self.present.discard(name)
            self.cond.notify_all()
        cb = self._on_join if put else self._on_leave
        if cb is not None:
            cb(name)

    def watch(self, publisher: zenoh.Publisher) -> zenoh.Publisher:
        """Wake ``wait`` whenever ``publisher``'s matching status changes."""
        self._listeners.append(publisher.declare_matching_listener(self._on_matching))
        return publisher

    def _on_matching(self, _status) -> None:
        with self.cond:
            self.cond.notify_all()

    def wait(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``ready()`` (evaluated under the lock at every change) or timeout."""
        with self.cond:
            return self.cond.wait_for(ready, timeout=timeout_s)

    def wait_for_names(self, names: Iterable[str], timeout_s: float,
                       publishers: Iterable[zenoh.Publisher] = ()) -> list[str]:
        """Wait until every process in ``names`` is alive and every publisher matched;
        returns what is still missing (empty when ready)."""
        names = set(names)
        pubs = list(publishers)

        def missing() -> list[str]:
            out = sorted(names - self.present, key=name_order)
            out += [f"a subscriber for {p.key_expr}" for p in pubs if not p.matching_status.matching]
            return out

        def ready() -> bool:
            # (the names first: asking Zenoh for a publisher's matching status costs ≈ 10 µs,
            # and the plant, woken twice per process that starts, has N + 2 publishers: a
            # full ``missing()`` at every wake cost it O(N²), ≈ 1 s of CPU at 256 followers)
            return names <= self.present and all(p.matching_status.matching for p in pubs)

        self.wait(ready, timeout_s)
        with self.cond:
            return missing()

    def close(self) -> None:
        self._on_join = self._on_leave = None
        for lst in self._listeners:
            try:
                lst.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass
        try:
            self._sub.undeclare()
        except (zenoh.ZError, RuntimeError):
            pass


def name_order(name: str) -> tuple:
    if name.startswith("agent-") and name[6:].isdigit():
        return (1, int(name[6:]))
    return (0, name)


# ----------------------------------------------------------------------------- wake-ups


class Waker:
    """Wakes this process's own blocking ``recv()`` on ``key`` (see module docstring).

    ``wake`` may run on any thread (Zenoh callbacks, the watchdog); it goes through its own
    publisher, never the Session object, so it cannot collide with the main thread closing
    the session; ``close`` (before the session closes) turns later wake-ups into no-ops."""

    def __init__(self, session: zenoh.Session, key: str):
        self.key = key
        self.nonce = b"zflock-wake:" + secrets.token_bytes(16)
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def wake(self) -> None:
        with self._lock:
            if self._pub is None:
                return
            try:
                self._pub.put(self.nonce)
            except (zenoh.ZError, RuntimeError):  # closing: nothing left to wake
                pass

    def is_wake(self, payload: bytes) -> bool:
        return payload == self.nonce

    def close(self) -> None:
        with self._lock:
            pub, self._pub = self._pub, None
        if pub is not None:
            try:
                pub.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass


class Watchdog:
    """Fires ``waker`` once when the current deadline passes without being moved.

    The receive loop calls ``arm(seconds)`` at the start of each wait (an attribute write)
    and ``disarm()`` when done; a daemon thread sleeps until the deadline and wakes the
    loop if the deadline is still the same when it expires.  The loop then asks
    ``expired()``.  ``arm`` sets the thread's kick only when the thread is parked with no
    deadline to sleep to (at the start, after ``disarm`` or a deadline that fired): while
    it sleeps to an earlier deadline it reads the moved one when it wakes, so a round
    costs no Event (a Python-level lock and condition, several µs per round at N = 4).
    """

    def __init__(self, waker: Waker):
        self._waker = waker
        self._deadline: float | None = None
        self._parked = False  # the thread waits for a kick (no deadline, or the one it fired)
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._thread = threading.Thread(target=self._run, name="zflock-watchdog", daemon=True)
        self._thread.start()

    def arm(self, seconds: float) -> None:
        self._deadline = time.monotonic() + seconds
        if self._parked:  # (read after the write: a thread parking now re-reads the deadline)
            self._kick.set()

    def disarm(self) -> None:
        self._deadline = None

    def expired(self) -> bool:
        d = self._deadline
        return d is not None and time.monotonic() >= d

    def _run(self) -> None:
        fired = None
        while not self._stop.is_set():
            d = self._deadline
            if d is None or d == fired:
                self._parked = True
                d = self._deadline  # re-read once parked: an arm() before it saw no one to kick
                if d is None or d == fired:
                    self._kick.wait()
                self._parked = False
                self._kick.clear()
                continue
            now = time.monotonic()
            if now < d:
                self._stop.wait(d - now)
                continue
            if self._deadline == d:  # not moved while we slept: the wait is overdue
                fired = d
                self._waker.wake()

    def close(self) -> None:
        self._stop.set()
        self._kick.set()
