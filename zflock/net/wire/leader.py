"""The leader's two messages (wire schema v3): the plant's request for a batch of rounds
and the leader's states of those rounds."""
from __future__ import annotations

from typing import Sequence

from zflock.core.scenario import MAX_LEADER_BATCH
from zflock.core.types import LeaderState
from zflock.net.wire.fields import _block, _float, _int, _unblock
from zflock.net.wire.header import Dims, WireError, _as_msg, _check, _header, _pack

# MAX_LEADER_BATCH (the scenario's bound on runtime.leader_batch_rounds) is also the most
# rounds one leader request or states message may carry: a larger one is refused on decode


def encode_leader_request(k: int, run: str, count: int = 1) -> bytes:
    msg = _header("leader_req", run, k, "plant", None)
    msg["n"] = int(count)
    return _pack(msg)


def decode_leader_request(data: bytes, *, run: str, round: int | None = None) -> tuple[int, int]:
    """(first round, number of rounds) the plant asks for."""
    msg = _as_msg(data)
    _check(msg, "leader_req", run, "plant", round)
    return msg["k"], _int(msg.get("n"), "n", 1, MAX_LEADER_BATCH)


def encode_leader_states(states: Sequence[LeaderState], run: str, digest: str | None = None) -> bytes:
    """Consecutive leader states (rounds k .. k+n−1) in one message."""
    first = states[0].round
    msg = _header("leader_state", run, first, "leader", {"sc": digest} if digest and first == 0 else None)
    msg["n"] = len(states)
    msg["t"] = [float(s.t) for s in states]
    msg["dims"] = [int(states[0].q.shape[0]), len(states)]
    msg["f"] = _block([s.q for s in states] + [s.qd for s in states] + [s.qdd for s in states])
    return _pack(msg)


def decode_leader_states(data: bytes, *, run: str, dims: Dims, round: int | None = None,
                         count: int | None = None, digest: str | None = None) -> list[LeaderState]:
    """The leader states of rounds k .. k+n−1 (``count``, when given, must be n)."""
    msg = _as_msg(data)
    _check(msg, "leader_state", run, "leader", round, digest)
    n = _int(msg.get("n"), "n", 1, MAX_LEADER_BATCH)
    if count is not None and n != count:
        raise WireError(f"{n} leader states where {count} were asked for")
    t = msg.get("t")
    if type(t) is not list or len(t) != n:
        raise WireError(f"field 't' is not a list of {n} times")
    times = [_float(x, "t") for x in t]
    p = dims.p
    q, qd, qdd = _unblock(msg, [p, n], [("q", (n, p)), ("qd", (n, p)), ("qdd", (n, p))])
    k = msg["k"]
    return [LeaderState(round=k + j, t=times[j], q=q[j], qd=qd[j], qdd=qdd[j]) for j in range(n)]
