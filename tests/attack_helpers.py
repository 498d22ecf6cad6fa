"""An outsider on the run's host, for tests/test_attacks.py: a plain Zenoh session of its
own (no certificate: ``--security off``), linked to every process of a run.

Every launched process connects to the outsider's tap (``also_connect``, as
tests/test_failures.py's injector), and the outsider connects to the orchestrator's
listener once it is up: it hears everything the run publishes and reaches every process
with what it publishes — more than a local user who can only connect to the plant's and the
orchestrator's ports (agents listen nowhere), so what holds here holds for them.
"""
from __future__ import annotations

import os
import socket
import threading
import time

import msgpack
import zenoh

from zflock.net import wire
from zflock.net.keys import RunKeys
from zflock.net.transport import ZenohOptions, free_port, loopback, open_session


class Outsider:
    def __init__(self, run_id: str, *, tuned: bool = True):
        self.keys = RunKeys(run_id)
        self.run_id = run_id
        self.tuned = tuned
        self.tap_port, self.orch_port = free_port(), free_port()
        self.tap = open_session(ZenohOptions(listen=(loopback(self.tap_port),), tuned=tuned))
        self.to_orch: zenoh.Session | None = None
        self._subs: list = []
        self._pubs: dict[tuple, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self.sent = 0
        self._linker = threading.Thread(target=self._link_orchestrator, daemon=True)
        self._linker.start()

    def run_kw(self) -> dict:
        """The keyword arguments of ``distributed_run`` that link the run to the outsider."""
        return {"also_connect": [loopback(self.tap_port)], "security": False,  # plain tcp: the outsider's case
                "opts": ZenohOptions(listen=(loopback(self.orch_port),), tuned=self.tuned)}

    def _link_orchestrator(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.orch_port), timeout=0.2).close()
            except OSError:
                time.sleep(0.02)
                continue
            self.to_orch = open_session(ZenohOptions(connect=(loopback(self.orch_port),), tuned=self.tuned))
            return

    def wait_linked(self, timeout_s: float = 30.0) -> None:
        self._linker.join(timeout_s)
        assert self.to_orch is not None, "the outsider could not reach the orchestrator"

    def listen(self, suffix: str, callback) -> None:
        """``callback(key, payload)`` for what the run publishes on ``<prefix>/<suffix>``."""
        def cb(sample):
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception as exc:  # noqa: BLE001 - an attack's bug must show in the test, not vanish
                print(f"outsider callback failed: {type(exc).__name__}: {exc}", flush=True)

        self._subs.append(self.tap.declare_subscriber(f"{self.keys.prefix}/{suffix}", cb,
                                                      allowed_origin=zenoh.Locality.REMOTE))

    def put(self, key: str, payload: bytes, block: bool = False) -> None:
        """Publish ``payload`` on ``key`` to every process of the run (``block``: with
        congestion control BLOCK, so that a large payload's fragments are not dropped)."""
        for s in (self.tap, self.to_orch):
            if s is None:
                continue
            with self._lock:
                pub = self._pubs.get((id(s), key, block))
                if pub is None:
                    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                    pub = self._pubs[(id(s), key, block)] = s.declare_publisher(key, congestion_control=cc)
            pub.put(payload)
        self.sent += 1

    def every_key(self, n: int) -> list[str]:
        """Every key a run of ``n`` followers uses (and a few it does not)."""
        k = self.keys
        names = ["plant", "leader", "orchestrator"] + [f"agent-{i}" for i in range(1, n + 1)]
        return ([k.meas(i) for i in range(1, n + 2)] + [k.ctrl(i) for i in range(1, n + 2)]
                + [k.leader_req, k.leader_state, k.telemetry] + [k.event(x) for x in names])

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        for s in (self.to_orch, self.tap):
            if s is not None:
                s.close()


def junk(run_id: str, captured: list[bytes], count: int, seed: int = 3) -> list[bytes]:
    """``count`` payloads that no process may act on: random bytes of many sizes, empty,
    msgpack that is not a map, maps without a version or of another version or run,
    captured messages of the run truncated, replayed as they were (stale or exact copies)
    and with a byte flipped."""
    import random

    rnd = random.Random(seed)
    out: list[bytes] = []
    base = {"v": wire.SCHEMA_VERSION, "type": "ctrl", "run": run_id, "k": 10 ** 9, "from": "agent-1"}
    makers = [
        lambda: os.urandom(rnd.choice((1, 7, 40, 300, 2000))),
        lambda: b"",
        lambda: msgpack.packb([1, 2, 3]),
        lambda: msgpack.packb({"type": "meas", "run": run_id}),
        lambda: msgpack.packb({**base, "v": 99}),
        lambda: msgpack.packb({**base, "run": "another-run"}),
        lambda: msgpack.packb(base),
    ]
    if captured:
        makers += [
            lambda: rnd.choice(captured),  # a replay: stale, or an exact copy of one taken
            lambda: rnd.choice(captured)[: rnd.randrange(1, 40)],  # truncated
            lambda: _flip(rnd.choice(captured), rnd),  # one byte flipped
        ]
    for _ in range(count):
        out.append(rnd.choice(makers)())
    return out


def _flip(data: bytes, rnd) -> bytes:
    """A byte of the map's head (its marker, the first key) flipped: the copy is then no
    message at all.  A flip further on, in a float of a leader batch still held for a later
    round, is a valid batch that differs from the leader's — a forgery, which the plant
    rightly ends the run for (tests of forged messages); it is not junk."""
    if not data:
        return b"\x00"
    i = rnd.randrange(min(3, len(data)))
    return data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:]
