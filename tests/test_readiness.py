"""transport.Readiness: the wait for a run's processes (liveliness tokens) and for this
process's publishers to be matched returns when both hold, says what is missing when
they do not, and asks Zenoh for the publishers' matching status only once every name is
present (at every wake before, it cost the plant O(N²) calls during a start-up)."""
from __future__ import annotations

import threading
import time

import zenoh

from zflock.net.keys import RunKeys
from zflock.net.transport import Readiness, ZenohOptions, session_config


class _Pub:
    """What Readiness reads of a publisher, counting the matching-status calls."""

    def __init__(self, key: str, matching: bool):
        self.key_expr = key
        self._matching = matching
        self.asked = 0

    @property
    def matching_status(self):
        self.asked += 1
        return type("Status", (), {"matching": self._matching})()


def _session():
    return zenoh.open(session_config(ZenohOptions()))


def test_wait_for_names_asks_publishers_only_once_every_name_is_there():
    keys = RunKeys("t-ready-1")
    names = [f"agent-{i}" for i in range(1, 7)]
    pubs = [_Pub(f"{keys.prefix}/meas/{i}", True) for i in range(40)]
    with _session() as s:
        ready = Readiness(s, keys)
        tokens = []

        def arrive():
            for n in names:  # one wake per arrival
                time.sleep(0.05)
                tokens.append(s.liveliness().declare_token(keys.alive_of(n)))

        t = threading.Thread(target=arrive)
        t.start()
        try:
            assert ready.wait_for_names(names, 10.0, pubs) == []
        finally:
            t.join()
            for tok in tokens:
                tok.undeclare()
            ready.close()
    # the predicate once the names are complete, then the final account: twice each at most
    # (a full account at every one of the ≥ 7 wakes asked each ≥ 8 times)
    assert all(p.asked <= 2 for p in pubs), [p.asked for p in pubs]


def test_wait_for_names_says_what_is_missing():
    keys = RunKeys("t-ready-2")
    pubs = [_Pub(f"{keys.prefix}/meas/1", True), _Pub(f"{keys.prefix}/meas/2", False)]
    with _session() as s:
        ready = Readiness(s, keys)
        tok = s.liveliness().declare_token(keys.alive_of("agent-1"))
        try:
            t0 = time.monotonic()
            missing = ready.wait_for_names(["agent-1", "agent-3"], 0.5, pubs)
            assert time.monotonic() - t0 >= 0.45  # it waited the whole timeout
            assert missing == ["agent-3", f"a subscriber for {keys.prefix}/meas/2"]
            assert ready.wait_for_names(["agent-1"], 0.3, pubs) == [f"a subscriber for {keys.prefix}/meas/2"]
            pubs[1]._matching = True
            assert ready.wait_for_names(["agent-1"], 5.0, pubs) == []
        finally:
            tok.undeclare()
            ready.close()
