"""The wire schema: every message zflock sends over Zenoh, versioned msgpack, one module.

Every message is a msgpack map with the header

    v     int   schema version (``SCHEMA_VERSION``; another version is rejected)
    type  str   "meas" | "ctrl" | "leader_req" | "leader_state" | "telemetry" | "event" | "control"
    run   str   run id (zflock/net/keys.py); must be the receiver's
    k     int   round number (≥ 0)
    from  str   sender: "plant", "leader", "agent-<i>", "orchestrator"
    sc    str   optional: the scenario digest; round-0 meas/ctrl/leader_state carry it and a
                receiver that knows its own digest rejects a mismatch

and the type's fields below.  Unknown extra fields are ignored (room for later fields: link
noise/delay/loss, restarts, signatures), so a newer sender that only adds fields still
talks to this build; a change of meaning bumps ``v``.

The floats of a message travel as one block ``f``: little-endian float64 bytes (so every
value crosses the wire bit for bit), the arrays one after another in C order, with their
sizes given by ``dims`` (checked against the receiver's scenario).  Neighbour ids are a
plain list of ints.  (Log records inside telemetry use the run log's array maps instead,
``{"nd": 1, "dtype": "<f8", "shape": [...], "data": <bin>}``, orchestrator/runlog.py.)

    meas          id, ids [k ints], dims [p, k], f = q ‖ qd ‖ rel_q (k,p) ‖ rel_qd (k,p)
                  plant → agent
    ctrl          id, dims [p, pθ, n, m], aj [m ints], f = u ‖ v ‖ v_dot ‖ s (p each)
                  ‖ theta_hat (pθ) ‖ beta (1) ‖ α_ii (1) ‖ α_ij for j in aj (m)  agent → plant
                  (v3: α sparse — follower i's own entry α_ii, which no round changes,
                  stands for every α_ij with the same bits; ``aj`` lists, ascending and
                  without i, the j whose α_ij differs, i.e. the neighbours follower i has
                  had: O(neighbours), not O(n), and lossless for any law's α)
    leader_req    n: the plant wants rounds k .. k+n−1                           plant → leader
    leader_state  n, t [n floats], dims [p, n], f = q (n,p) ‖ qd (n,p) ‖ qdd (n,p)
                  the leader's states of rounds k .. k+n−1                       leader → plant
                  (v2: batches of rounds — the leader listens to no one, so the plant
                  asks a batch ahead and the leader process wakes once per batch)
    telemetry     seq, part, parts, n_records, last_k, data <bin>                plant → orch.
                  (one batch of packed log records, split in parts of ≤ PART_BYTES: Zenoh's
                  lowlatency transport does not fragment; see ``TelemetryAssembler``)
    event         kind, level, text, optional who, stats                         any → orch.
                  (kind "health": the plant's once-a-second stats, ``HEALTH_FIELDS``,
                  every number checked finite and bounded on decoding)
    control       cmd ("pause" | "resume" | "step" | "pace"), seq, rounds (step:
                  ≥ 1), pace (pace: > 0, or nil for as fast as it goes)          orch. → plant
                  (k: the orchestrator's last logged round, for the log only; ``seq``
                  counts up from 1 in each run, and the plant takes a control only if
                  its seq is above the last one taken: a replayed old one is refused)

Decoding checks, in order: a msgpack map; the version; the type; the run id; the sender
against the key the message came on; the round (int ≥ 0, and the one expected when the
caller says which); ``dims`` and the block's length against ``Dims``; every float finite.
Anything wrong raises ``WireError`` (a ``ValueError``) whose text is the reason, and the
message never reaches the step functions.

The per-round messages have a compiled codec (zflock/core/_kernels.pyx, "the wire codec"):
``MeasEncoder`` (the plant's N measurements of a round in one call), ``FollowerCodec`` (a
follower's parse and encode; agent/law.py ``CompiledLaw.step_wire`` fuses them with the
law) and ``CtrlDecoder`` (the plant's parse of each answer).  They write the bytes the
encoders below write, and their parsers accept exactly that layout with every check
above passed; anything else (another layout, an extra field, a message to reject) goes
to the decoders below, which accept it or name the reason.  Likewise the records of a
telemetry batch (``unpack_records``: ``_kernels.decode_records`` parses the layout the
plant's packer writes, every check of ``unpack_record`` passed, into one block per
quantity of the batch; any other record goes to ``unpack_record``, the oracle).

Before any decoding, a receiver checks two things on the raw bytes, in the Zenoh callback
(zflock/net/inbox.py), so that junk never reaches its queue:

* the length, against ``Limits`` — the largest message of each type this scenario can
  produce (its n, p, pθ, leader batch and telemetry batch; a measurement is largest with
  all n other agents in range), derived by encoding that largest message;
* the header layout: every encoder here packs the header first, in the order
  v, type, run, k, from, as a msgpack map of at most 15 entries, so a message of a given
  type, run and round starts with known bytes (``header_prefix``).  A receiver admits only
  the rounds it can act on (the one it waits for, and the last few, to spot a second,
  different message for a round already taken: ``explain_header`` says why a payload was
  turned away).

Event texts are made printable on decoding (``printable``): control characters, line
and paragraph separators and bidi controls are escaped, so no text can forge a line of a
log.
"""
from __future__ import annotations

import hashlib
import math
import struct
import sys
from itertools import chain
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import msgpack
import numpy as np

from zflock.core.faults import fault_key_shapes
from zflock.core.pacing import MAX_STEP_ROUNDS
from zflock.core.record import CONTROL_KEYS, OPTIONAL_KEYS, STATE_KEYS, alpha_dense, alpha_sparse
from zflock.core.types import AgentOutput, LeaderState, Measurement, Measurements, output_floats

SCHEMA_VERSION = 3
"""v3: the ctrl message's α is sparse (see above); v2: leader states in batches."""
SUPPORTED_VERSIONS = frozenset({SCHEMA_VERSION})
PART_BYTES = 32 * 1024
"""Largest telemetry chunk: well under the ~49 KB a lowlatency Zenoh link carries."""
MAX_MESSAGE_BYTES = 48_000
"""Largest non-telemetry message encoded (Zenoh's lowlatency transport has no
fragmentation, and a larger message is lost silently).  At p = 3 this allows ~990
neighbours per measurement."""
MAX_TEXT = 2000
"""Longest event text [characters]; longer texts are cut (also to fit ``MAX_EVENT_BYTES``)."""
MAX_EVENT_BYTES = 12_000
"""Largest encoded event: its text, a few header fields and a small ``stats`` map."""
EVENT_KINDS = ("log", "ready", "finished", "abort", "stop", "rejected", "health")
LEVELS = ("debug", "info", "warning", "error")

_F8 = np.dtype("<f8")
_I8 = np.dtype("<i8")
_B1 = np.dtype("|b1")
_RECORD_DTYPES = {"<f8": _F8, "<i8": _I8, "|b1": _B1}
_FLOAT_DTYPES = {"<f8": _F8}
_LITTLE = sys.byteorder == "little"


class WireError(ValueError):
    """A message that must not be acted on; ``str(err)`` is the reason."""


class DigestMismatch(WireError):
    """A round-0 message from a process that loaded another scenario: unlike other bad
    messages, no later message can repair this, so the receiver ends the run."""


@dataclass(frozen=True)
class Dims:
    """Sizes every message of one scenario must have: n followers, p = dof, pθ."""

    n: int
    p: int
    n_params: int

    @classmethod
    def of(cls, sc) -> "Dims":
        return cls(n=int(sc.n_followers), p=int(sc.dof), n_params=int(sc.model.n_params))


# ----------------------------------------------------------------------------- arrays


_SCAN_BYTES = 512
"""Up to this size a float block is checked for finiteness value by value in Python,
above it with numpy (the two cost the same at ~64 floats, measured)."""


def _first_nonfinite(f: bytes) -> int | None:
    """Index of the first non-finite number in ``f`` (little-endian float64s), or None."""
    if _LITTLE and len(f) <= _SCAN_BYTES:
        if all(map(math.isfinite, memoryview(f).cast("d"))):
            return None
    elif bool(np.isfinite(np.frombuffer(f, dtype=_F8)).all()):
        return None
    return int(np.flatnonzero(~np.isfinite(np.frombuffer(f, dtype=_F8)))[0])


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def unpack_array(obj: Any, name: str, shape: tuple[int, ...], dtypes: dict) -> np.ndarray:
    """Validate and decode an array map of ``shape`` and one of ``dtypes`` (float64 ones
    finite): a read-only view of the message's bytes."""
    # fast path: a float64 array of the expected shape (every record of a healthy run)
    if type(obj) is dict and obj.get("dtype") == "<f8":
        data = obj.get("data")
        if (type(data) is bytes and obj.get("shape") == list(shape)
                and len(data) == 8 * math.prod(shape)):
            if _first_nonfinite(data) is not None:
                raise WireError(f"field '{name}' holds a non-finite number")
            arr = np.frombuffer(data, dtype=_F8)
            return arr.reshape(shape) if len(shape) != 1 else arr
    return _unpack_array_checked(obj, name, shape, dtypes)


def _unpack_array_checked(obj: Any, name: str, shape: tuple[int, ...], dtypes: dict) -> np.ndarray:
    if type(obj) is not dict:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected an array map")
    dtype_name = obj.get("dtype")
    dt = dtypes.get(dtype_name) if type(dtype_name) is str else None
    if dt is None:
        raise WireError(f"field '{name}' has dtype {dtype_name!r}, expected '<f8'")
    shp = obj.get("shape")
    if type(shp) is not list or not all(type(s) is int and 0 <= s < 1 << 31 for s in shp):
        raise WireError(f"field '{name}' has a malformed shape {shp!r}")
    if tuple(shp) != shape:
        raise WireError(f"field '{name}' has shape {_shape_str(shp)}, expected {_shape_str(shape)}")
    data = obj.get("data")
    if type(data) is not bytes:
        raise WireError(f"field '{name}' has no binary data")
    if len(data) != math.prod(shp) * dt.itemsize:
        raise WireError(f"field '{name}' has {len(data)} bytes for shape {_shape_str(shp)}")
    arr = np.frombuffer(data, dtype=dt)
    if dt is _F8 and not np.isfinite(arr).all():
        raise WireError(f"field '{name}' holds a non-finite number")
    return arr.reshape(shp) if len(shp) != 1 else arr


def _float(obj: Any, name: str) -> float:
    if type(obj) is not float and type(obj) is not int:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected a number")
    x = float(obj)
    if not math.isfinite(x):
        raise WireError(f"field '{name}' = {x!r} is not finite")
    return x


def _int(obj: Any, name: str, lo: int = 0, hi: int = 1 << 62) -> int:
    if type(obj) is not int:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected an integer")
    if not lo <= obj <= hi:
        raise WireError(f"field '{name}' = {obj} is outside {lo}..{hi}")
    return obj


def _str(obj: Any, name: str, limit: int = 256) -> str:
    if type(obj) is not str:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected a string")
    if len(obj) > limit:
        raise WireError(f"field '{name}' is longer than {limit} characters")
    return obj


# ----------------------------------------------------------------------------- header


def _pack(msg: dict, limit: int | None = MAX_MESSAGE_BYTES) -> bytes:
    data = msgpack.packb(msg, use_bin_type=True)
    if limit is not None and len(data) > limit:
        raise WireError(f"a '{msg['type']}' message of {len(data)} bytes exceeds the {limit}-byte frame limit")
    return data


def _header(type_: str, run: str, k: int, sender: str, extra: dict | None) -> dict:
    msg = {"v": SCHEMA_VERSION, "type": type_, "run": run, "k": int(k), "from": sender}
    if extra:
        for key, value in extra.items():
            msg.setdefault(key, value)
    return msg


def unpack(data: bytes) -> dict:
    """The raw map of a message after the checks common to every type (msgpack map,
    version, type name, run id string, round, sender string)."""
    if type(data) is not bytes:
        try:
            data = bytes(data)
        except Exception:  # noqa: BLE001 - anything that is not bytes is malformed
            raise WireError("payload is not bytes") from None
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise WireError(f"not msgpack ({type(exc).__name__})") from None
    if type(msg) is not dict:
        raise WireError(f"message is a msgpack {type(msg).__name__}, expected a map")
    v = msg.get("v")
    if type(v) is not int:
        raise WireError("message has no schema version 'v'")
    if v not in SUPPORTED_VERSIONS:
        raise WireError(f"schema version {v}, this build speaks {sorted(SUPPORTED_VERSIONS)}")
    for name in ("type", "run", "from"):
        if type(msg.get(name)) is not str:
            raise WireError(f"header field '{name}' missing or not a string")
    k = msg.get("k")
    if type(k) is not int or k < 0:
        raise WireError(f"header field 'k' = {k!r} is not a round number")
    return msg


def _as_msg(data: "bytes | dict") -> dict:
    """``data`` as a header-checked map: bytes are unpacked; a map is taken to come from
    ``unpack`` already (a receiver that dispatches on ``type`` unpacks once)."""
    return data if type(data) is dict else unpack(data)


def _check(msg: dict, type_: str, run: str, sender: str | None, round_: int | None,
           digest: str | None = None) -> None:
    if msg["type"] != type_:
        raise WireError(f"a '{msg['type']}' message where a '{type_}' message belongs")
    if msg["run"] != run:
        raise WireError(f"message of run {msg['run']!r}, this is run {run!r}")
    if sender is not None and msg["from"] != sender:
        raise WireError(f"sender {msg['from']!r} may not send on this key (only {sender!r})")
    _check_round(msg, round_)
    if digest is not None:
        sc = msg.get("sc")
        if sc is not None and sc != digest:
            raise DigestMismatch(f"{msg['from']!r} runs scenario digest {sc!r}, this process {digest!r} "
                                 "(started with another scenario file or other --set overrides?)")
        if sc is None and msg["k"] == 0:
            raise WireError("round-0 message without the scenario digest 'sc'")


def _check_round(msg: dict, round_: int | None) -> None:
    if round_ is not None and msg["k"] != round_:
        k = msg["k"]
        what = "stale" if k < round_ else "early"
        raise WireError(f"{what} message: round {k}, expected round {round_}")


def sender_of(data: bytes) -> str | None:
    """Best-effort sender of a payload, for a rejection log line (never trusted)."""
    try:
        msg = msgpack.unpackb(data, raw=False)
        s = msg.get("from") if isinstance(msg, dict) else None
        return s if isinstance(s, str) and len(s) < 64 else None
    except Exception:  # noqa: BLE001
        return None


_FIXMAPS = frozenset(bytes([b]) for b in range(0x80, 0x90))


def header_prefix(type_: str, run: str, k: int | None = None) -> bytes:
    """The bytes a message of ``type_`` for ``run`` (and round ``k``) starts with after
    its map byte: its header packed as ``_header`` packs it (v, type, run, k first)."""
    head = {"v": SCHEMA_VERSION, "type": type_, "run": run}
    if k is not None:
        head["k"] = int(k)
    return msgpack.packb(head, use_bin_type=True)[1:]


class HeaderPrefixes:
    """``header_prefix(type_, run, k)`` for the rounds a receiver admits, rebuilt every
    round: only a round not seen lately is packed anew (``of(rounds)``)."""

    def __init__(self, type_: str, run: str, keep: int = 8):
        self._base = header_prefix(type_, run) + b"\xa1k"
        self._cache: dict[int, bytes] = {}
        self._keep = int(keep)

    def of(self, rounds: Iterable[int]) -> tuple[bytes, ...]:
        cache = self._cache
        out = []
        for k in rounds:
            p = cache.get(k)
            if p is None:
                if len(cache) >= self._keep:
                    del cache[min(cache)]
                p = cache[k] = self._base + msgpack.packb(int(k))
            out.append(p)
        return tuple(out)


def header_prefixes(type_: str, run: str, rounds: Iterable[int]) -> tuple[bytes, ...]:
    """``header_prefix`` for each of ``rounds``."""
    return HeaderPrefixes(type_, run).of(rounds)


def has_header(data: bytes, prefixes: tuple[bytes, ...]) -> bool:
    """Whether ``data`` is a msgpack map (of ≤ 15 entries) starting with one of
    ``prefixes`` (``header_prefix``): two C calls, cheap enough for every message."""
    return data[:1] in _FIXMAPS and data.startswith(prefixes, 1)


def explain_header(data: bytes, type_: str, run: str, rounds: Sequence[int] | None = None,
                   none_open: str | None = None) -> str:
    """Why ``data`` does not start with a header of ``type_``, ``run`` and one of
    ``rounds`` — the first of them the round waited for, the others those still checked
    for conflicts (the reason a receiver logs for a payload it turned away); ``none_open``
    is the reason when ``rounds`` is empty."""
    try:
        msg = unpack(data)
    except WireError as exc:
        return str(exc)
    if msg["type"] != type_:
        return f"a '{msg['type'][:32]}' message where a '{type_}' message belongs"
    if msg["run"] != run:
        return f"message of run {msg['run'][:140]!r}, this is run {run!r}"
    if rounds is not None:
        if not rounds:
            return none_open or f"a '{type_}' message while none is expected"
        k = msg["k"]
        if k not in rounds:
            return f"{'stale' if k < min(rounds) else 'early'} message: round {k}, expected round {rounds[0]}"
    return "header not packed as this build packs it (v, type, run, k first)"


def printable(text: str) -> str:
    """``text`` with every character that is not printable (control characters, line and
    paragraph separators, format characters such as bidi overrides) escaped as ``\\xNN``
    / ``\\uNNNN``: one line, shown as it is."""
    if text.isprintable():
        return text
    out = []
    for ch in text:
        if ch.isprintable():
            out.append(ch)
        else:
            o = ord(ch)
            out.append(f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}")
    return "".join(out)


# ----------------------------------------------------------------------------- float blocks


def _block(arrays) -> bytes:
    """Arrays as one block of little-endian float64, each in C order, one after another."""
    return b"".join(x.tobytes() if type(x) is np.ndarray and x.dtype == _F8
                    else np.ascontiguousarray(x, dtype=_F8).tobytes() for x in arrays)


def _checked_block(msg: dict, dims_expected: list, total: int) -> bytes:
    """The message's float block ``f`` once ``dims`` and its length are as expected."""
    got = msg.get("dims")
    if got != dims_expected:
        raise WireError(f"field 'dims' = {got!r}, expected {dims_expected}")
    f = msg.get("f")
    if type(f) is not bytes:
        raise WireError("field 'f' (the float block) is missing or not binary")
    if len(f) != 8 * total:
        raise WireError(f"field 'f' has {len(f)} bytes, expected {8 * total} for dims {dims_expected}")
    return f


def _nonfinite(names: Sequence[str], sizes: Sequence[int], bad: int, value: float) -> WireError:
    """The error for element ``bad`` of a block (``value`` is not finite), naming its part."""
    lo = 0
    for name, n in zip(names, sizes):
        if bad < lo + n:
            break
        lo += n
    return WireError(f"'{name}' holds a non-finite number ({value!r} at element {bad - lo})")


def _unblock(msg: dict, dims_expected: list, parts: list[tuple[str, tuple]]) -> list[np.ndarray]:
    """Validate the message's ``dims`` and float block ``f`` and cut it into arrays:
    ``parts`` lists (name, shape) in block order.  The arrays are read-only views of the
    message's bytes (no copy), as the plant's own measurements are read-only."""
    sizes = [math.prod(sh) for _, sh in parts]
    total = sum(sizes)
    f = _checked_block(msg, dims_expected, total)
    a = np.frombuffer(f, dtype=_F8)
    bad = _first_nonfinite(f)
    if bad is not None:
        raise _nonfinite([name for name, _ in parts], sizes, bad, float(a[bad]))
    out = []
    lo = 0
    for (_, sh), n in zip(parts, sizes):
        part = a[lo:lo + n]
        out.append(part.reshape(sh) if len(sh) != 1 else part)
        lo += n
    return out


# ----------------------------------------------------------------------------- measurement


def encode_measurement(m: Measurement, run: str, digest: str | None = None) -> bytes:
    msg = _header("meas", run, m.round, "plant", {"sc": digest} if digest and m.round == 0 else None)
    msg["id"] = int(m.follower_id)
    ids = m.neighbour_ids
    msg["ids"] = ids.tolist() if isinstance(ids, np.ndarray) else [int(j) for j in ids]
    msg["dims"] = [len(m.q), len(msg["ids"])]
    msg["f"] = _block((m.q, m.qd, m.rel_q, m.rel_qd))
    return _pack(msg)


def decode_measurement_flat(data: "bytes | dict", *, run: str, follower_id: int, dims: Dims,
                            round: int | None = None, digest: str | None = None) -> tuple[int, tuple, bytes]:
    """Follower ``follower_id``'s measurement (it arrived on ``meas/<follower_id>``) as
    (round, neighbour ids as a tuple of ints, the float block ``f`` as it came:
    q ‖ q̇ ‖ rel_q ‖ rel_q̇, little-endian float64) — what a follower's step takes
    (agent/law.py ``FollowerLaw.step_flat``), validated as every message is."""
    msg = _as_msg(data)
    _check(msg, "meas", run, "plant", None, digest)
    fid = _int(msg.get("id"), "id", 1, dims.n)
    if fid != follower_id:
        raise WireError(f"measurement for follower {fid} on follower {follower_id}'s key")
    _check_round(msg, round)
    ids_raw = msg.get("ids")
    if type(ids_raw) is not list or not all(type(j) is int for j in ids_raw):
        raise WireError("field 'ids' is not a list of integers")
    if ids_raw != sorted(set(ids_raw)):
        raise WireError("field 'ids' is not sorted and unique")
    if ids_raw and (ids_raw[0] < 0 or ids_raw[-1] > dims.n or follower_id in ids_raw):
        raise WireError(f"field 'ids' = {ids_raw} names an agent outside 0..{dims.n} or itself")
    nk, p = len(ids_raw), dims.p
    sizes = (p, p, nk * p, nk * p)
    f = _checked_block(msg, [p, nk], sum(sizes))
    bad = _first_nonfinite(f)
    if bad is not None:
        raise _nonfinite(_MEAS_NAMES, sizes, bad, struct.unpack_from("<d", f, 8 * bad)[0])
    return msg["k"], tuple(ids_raw), f


def decode_measurement(data: bytes, *, run: str, follower_id: int, dims: Dims,
                       round: int | None = None, digest: str | None = None) -> Measurement:
    """Follower ``follower_id``'s measurement as a ``Measurement`` of tuples of floats (rows
    of tuples for rel_q, rel_qd) and a tuple of ids (``decode_measurement_flat``'s checks)."""
    k, ids, f = decode_measurement_flat(data, run=run, follower_id=follower_id, dims=dims, round=round,
                                        digest=digest)
    nk, p = len(ids), dims.p
    v = struct.unpack(f"<{len(f) // 8}d", f)
    rel_q = tuple(tuple(v[lo:lo + p]) for lo in range(2 * p, 2 * p + nk * p, p))
    rel_qd = tuple(tuple(v[lo:lo + p]) for lo in range(2 * p + nk * p, 2 * p + 2 * nk * p, p))
    return Measurement(round=k, follower_id=follower_id, q=tuple(v[:p]), qd=tuple(v[p:2 * p]),
                       neighbour_ids=ids, rel_q=rel_q, rel_qd=rel_qd)


_MEAS_NAMES = ("q", "qd", "rel_q", "rel_qd")


# ----------------------------------------------------------------------------- agent output


def _encode_ctrl(k: int, follower_id: int, p: int, n_params: int, floats: Sequence[float], run: str,
                 digest: str | None) -> bytes:
    """A ctrl message from follower ``follower_id``'s answer as ``types.output_floats``
    (u, v, v̇, s, θ̂, α (n+1), β), α made sparse (see the module docstring)."""
    i = int(follower_id)
    a0 = 4 * p + n_params
    n = len(floats) - a0 - 2
    if not 1 <= i <= n:
        raise WireError(f"follower {i}'s answer holds α for agents 0..{n}: it has no α_ii")
    dense = np.ascontiguousarray(floats, dtype=_F8)
    alpha = dense[a0:a0 + n + 1]
    aj = np.flatnonzero(alpha.view(_I8) != alpha.view(_I8)[i])
    msg = _header("ctrl", run, k, f"agent-{i}", {"sc": digest} if digest and k == 0 else None)
    msg["id"] = i
    msg["dims"] = [p, n_params, n, len(aj)]
    msg["aj"] = aj.tolist()
    msg["f"] = _block((dense[:a0], dense[-1:], alpha[i:i + 1], alpha[aj]))
    return _pack(msg)


def encode_output(o: AgentOutput, run: str, digest: str | None = None) -> bytes:
    return _encode_ctrl(o.round, o.follower_id, len(o.u), len(o.theta_hat), output_floats(o), run, digest)


def encode_output_block(k: int, follower_id: int, block, dims: Dims, run: str, digest: str | None = None) -> bytes:
    """A ctrl message from the answer as one float block (``types.output_floats`` order,
    little-endian float64 bytes or an array): what ``FollowerLaw.step_flat`` returns."""
    floats = np.frombuffer(block, dtype=_F8) if isinstance(block, (bytes, bytearray, memoryview)) else block
    return _encode_ctrl(k, follower_id, dims.p, dims.n_params, floats, run, digest)


_OUTPUT_NAMES = CONTROL_KEYS  # an AgentOutput's fields, in its block order


def _output_sizes(dims: Dims) -> tuple[int, ...]:
    p = dims.p
    return (p, p, p, p, dims.n_params, dims.n + 1, 1)


def _output_msg(data: "bytes | dict", run: str, follower_id: int, dims: Dims, round: int | None,
                digest: str | None) -> dict:
    msg = _as_msg(data)
    _check(msg, "ctrl", run, f"agent-{follower_id}", None, digest)
    fid = _int(msg.get("id"), "id", 1, dims.n)
    if fid != follower_id:
        raise WireError(f"output of follower {fid} on follower {follower_id}'s key")
    _check_round(msg, round)
    return msg


def decode_output_block(data: bytes, *, run: str, follower_id: int, dims: Dims,
                        round: int | None = None, digest: str | None = None) -> bytes:
    """Follower ``follower_id``'s answer (it arrived on ``ctrl/<follower_id>``) as one dense
    float block (``types.output_floats`` order, α over all n + 1 agents, little-endian
    float64 bytes) for ``types.Controls.from_blocks``: the plant stacks the blocks of all
    followers instead of building N objects."""
    msg = _output_msg(data, run, follower_id, dims, round, digest)
    p, npar, n = dims.p, dims.n_params, dims.n
    got = msg.get("dims")
    if not (type(got) is list and len(got) == 4 and got[:3] == [p, npar, n] and type(got[3]) is int
            and 0 <= got[3] <= n):
        raise WireError(f"field 'dims' = {got!r}, expected [{p}, {npar}, {n}, m] (0 <= m <= {n})")
    m = got[3]
    aj = msg.get("aj")
    if type(aj) is not list or len(aj) != m or not all(type(j) is int for j in aj):
        raise WireError(f"field 'aj' is not a list of {m} integers")
    if aj != sorted(set(aj)) or (aj and (aj[0] < 0 or aj[-1] > n)) or follower_id in aj:
        raise WireError(f"field 'aj' = {aj[:16]} is not ascending agent ids in 0..{n} without {follower_id}")
    a0 = 4 * p + npar
    f = _checked_block(msg, got, a0 + 2 + m)
    bad = _first_nonfinite(f)
    if bad is not None:
        value = struct.unpack_from("<d", f, 8 * bad)[0]
        if bad < a0:
            raise _nonfinite(_OUTPUT_NAMES[:5], (p, p, p, p, npar), bad, value)
        if bad == a0:
            raise WireError(f"'beta' holds a non-finite number ({value!r} at element 0)")
        j = follower_id if bad == a0 + 1 else aj[bad - a0 - 2]
        raise WireError(f"'alpha' holds a non-finite number ({value!r} at element {j})")
    vals = np.frombuffer(f, dtype=_F8)
    out = np.empty(a0 + n + 2, dtype=_F8)
    out[:a0] = vals[:a0]
    out[a0:a0 + n + 1] = vals[a0 + 1]
    out[a0 + np.asarray(aj, dtype=np.int64)] = vals[a0 + 2:]
    out[-1] = vals[a0]
    return out.tobytes()


def decode_output(data: bytes, *, run: str, follower_id: int, dims: Dims,
                  round: int | None = None, digest: str | None = None) -> AgentOutput:
    """Follower ``follower_id``'s answer (it arrived on ``ctrl/<follower_id>``), its
    vectors as tuples of floats, as the follower's step built them."""
    msg = _output_msg(data, run, follower_id, dims, round, digest)
    f = decode_output_block(msg, run=run, follower_id=follower_id, dims=dims, round=round, digest=digest)
    vals = struct.unpack(f"<{len(f) // 8}d", f)
    cut = []
    lo = 0
    for size in _output_sizes(dims):
        cut.append(tuple(vals[lo:lo + size]))
        lo += size
    u, v, v_dot, s, theta_hat, alpha, beta = cut
    return AgentOutput(round=msg["k"], follower_id=follower_id, u=u, v=v, v_dot=v_dot, s=s, theta_hat=theta_hat,
                       alpha=alpha, beta=beta[0])


# ----------------------------------------------------------------------------- the per-round codecs


class _Head:
    """The bytes every message of one type, run and sender starts with, as ``_header`` and
    msgpack pack them (map byte, v, type, run, k, from and, in round 0, sc): the compiled
    codec writes and checks the rest (zflock/core/_kernels.pyx, "the wire codec")."""

    def __init__(self, type_: str, run: str, sender: str | None, digest: str | None, fields: int):
        self._base = header_prefix(type_, run) + b"\xa1k"
        self.sender = b"" if sender is None else msgpack.packb("from") + msgpack.packb(sender)
        self.sc = msgpack.packb("sc") + msgpack.packb(digest) if digest else b""
        self._entries = 5 + fields
        self.opening = bytes((0x80 | self._entries,)) + self._base
        """The map byte, v, type, run and "k" of a message without ``sc`` (every round but 0):
        ``common(k)`` is this and k packed (``FollowerCodec.heads`` packs k once for two)."""
        self._k = -1
        self._common = b""

    def common(self, k: int) -> bytes:
        """Map byte, v, type, run, k (the sender's part is ``sender`` and, in round 0, ``sc``)."""
        if k != self._k:
            opening = bytes((0x80 | (self._entries + 1),)) + self._base if k == 0 and self.sc else self.opening
            self._common = opening + msgpack.packb(int(k))
            self._k = k
        return self._common

    def of(self, k: int) -> bytes:
        return self.common(k) + self.sender + (self.sc if k == 0 else b"")


def _codec():
    from zflock.core import kernels

    return kernels._ext if kernels.AVAILABLE else None


class MeasEncoder:
    """The plant's ``meas`` messages of a round, all at once: from the stacked
    ``types.Measurements`` in one compiled call (the same bytes as ``encode_measurement``
    of each follower's ``Measurement``, tests/test_wire.py), else one by one."""

    def __init__(self, run: str, digest: str | None = None):
        self.run, self.digest = run, digest
        self._head = _Head("meas", run, "plant", digest, 4)
        self._ext = _codec()

    def encode_all(self, meas) -> list[bytes]:
        if self._ext is not None and isinstance(meas, Measurements):
            try:
                return self._ext.encode_meas_all(self._head.of(meas.round), meas.q, meas.qd, meas.offsets, meas.cols,
                                                 meas.rel_q, meas.rel_qd, MAX_MESSAGE_BYTES)
            except ValueError as exc:
                raise WireError(str(exc)) from None
        return [encode_measurement(m, self.run, self.digest) for m in meas]


class CtrlDecoder:
    """The plant's decoder of the followers' answers: ``decode_block(payload, i, k)`` is
    ``decode_output_block`` — the same checks, the same block — with the compiled codec's
    parse first; anything it does not take (another layout, a message to reject) goes
    through ``decode_output_block``, which accepts it or names the reason."""

    def __init__(self, run: str, digest: str | None, dims: Dims):
        self.run, self.digest, self.dims = run, digest, dims
        self._head = _Head("ctrl", run, None, digest, 4)
        self._senders = [b""] + [msgpack.packb("from") + msgpack.packb(f"agent-{i}") for i in range(1, dims.n + 1)]
        self._ext = _codec()

    def parse_block(self, payload: bytes, follower_id: int, k: int) -> bytes | None:
        """The block of agent-``follower_id``'s answer for round k if it is in exactly the
        compiled codec's layout (the whole header of round k from that sender) and passes
        every check; else None (``decode_block`` then accepts it or says why)."""
        if self._ext is None or type(payload) is not bytes:
            return None
        d = self.dims
        sender = self._senders[follower_id] + (self._head.sc if k == 0 else b"")
        return self._ext.parse_ctrl(payload, self._head.common(k), sender, follower_id, d.n, d.p, d.n_params)

    def decode_block(self, payload: bytes, follower_id: int, k: int) -> bytes:
        block = self.parse_block(payload, follower_id, k)
        if block is not None:
            return block
        return decode_output_block(payload, run=self.run, follower_id=follower_id, dims=self.dims, round=k,
                                   digest=self.digest)


class FollowerCodec:
    """Follower i's two per-round messages: ``decode(payload, k)`` is
    ``decode_measurement_flat`` (compiled parse first, the general decoder for anything it
    does not take) and ``encode(k, block)`` is ``encode_output_block`` (compiled)."""

    def __init__(self, run: str, digest: str | None, dims: Dims, follower_id: int):
        self.run, self.digest, self.dims, self.follower_id = run, digest, dims, int(follower_id)
        self._meas = _Head("meas", run, "plant", digest, 4)
        self._ctrl = _Head("ctrl", run, f"agent-{self.follower_id}", digest, 4)
        self._opened = (self._meas.opening, self._meas.sender, self._ctrl.opening, self._ctrl.sender)
        self._ext = _codec()

    @property
    def compiled(self) -> bool:
        return self._ext is not None

    def heads(self, k: int) -> tuple[bytes, bytes]:
        """(the meas header expected for round k, the ctrl header of the answer): what the
        compiled follower round (agent/law.py ``CompiledLaw.step_wire``) parses and writes
        after.  ``_Head.of`` of both, with k packed once: every round of a follower calls it."""
        if k == 0:
            return self._meas.of(0), self._ctrl.of(0)
        kb = msgpack.packb(int(k))
        meas_open, meas_sender, ctrl_open, ctrl_sender = self._opened
        return meas_open + kb + meas_sender, ctrl_open + kb + ctrl_sender

    def parse(self, payload: bytes, k: int) -> tuple[tuple, bytes] | None:
        """(ids, f) of a measurement for round k in exactly the compiled codec's layout
        that passes every check, else None (``decode`` then accepts it or says why not)."""
        if self._ext is None or type(payload) is not bytes:
            return None
        d = self.dims
        return self._ext.parse_meas(payload, self._meas.of(k), self.follower_id, d.n, d.p)

    def decode(self, data: "bytes | dict", k: int) -> tuple[tuple, bytes]:
        got = self.parse(data, k)
        if got is not None:
            return got
        _, ids, f = decode_measurement_flat(data, run=self.run, follower_id=self.follower_id, dims=self.dims,
                                            round=k, digest=self.digest)
        return ids, f

    def encode(self, k: int, block) -> bytes:
        if self._ext is not None:
            d = self.dims
            try:
                return self._ext.encode_ctrl(self._ctrl.of(k), self.follower_id, d.n, d.p, d.n_params, block,
                                             MAX_MESSAGE_BYTES)
            except ValueError as exc:
                raise WireError(str(exc)) from None
        return encode_output_block(k, self.follower_id, block, self.dims, self.run, self.digest)


# ----------------------------------------------------------------------------- leader


MAX_LEADER_BATCH = 4096
"""Most rounds one leader request may ask for (the scenario allows far fewer)."""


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


# ----------------------------------------------------------------------------- records


def _record_default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.str not in _RECORD_DTYPES:
            arr = arr.astype(_F8)
        return {"nd": 1, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    raise TypeError(f"cannot send a value of type {type(obj).__name__} in a record")


def pack_record(record: dict) -> bytes:
    """One log record (zflock/core/record.py) as msgpack, arrays as array maps, α sparse
    (``_pack_alpha``); ``unpack_record`` gives the same record back, α dense."""
    alpha = record.get("alpha")
    if type(alpha) is np.ndarray and alpha.ndim == 2 and alpha.shape[1] == alpha.shape[0] + 1 and alpha.dtype == _F8:
        record = dict(record, alpha=_pack_alpha(alpha))  # (another α is packed as it is: the reader rejects it)
    return msgpack.packb(record, default=_record_default, use_bin_type=True)


def pack_round(plant, leader, measurements, controls, faults=None, answered=None) -> bytes:
    """``pack_record(make_record(plant, leader, measurements, controls, faults))`` — the
    same bytes — in one compiled call from the plant's arrays when the round has no fault
    fields and the kernels are built (the plant packs a record every round); else exactly
    that.  ``answered`` ((n,) bool, runs under ``runtime.on_follower_loss`` "drift" or
    "restart") is the record's optional last key ``ANSWERED_KEY`` (zflock/core/outages.py),
    packed by the same call."""
    ext = _codec()
    if (ext is not None and faults is None and isinstance(measurements, Measurements)
            and type(controls).__name__ == "Controls" and controls.flat.dtype == _F8
            and (answered is None or (type(answered) is np.ndarray and answered.dtype == _B1
                                      and answered.shape == (controls.flat.shape[0],)))):
        fill, offsets, cols, vals = alpha_sparse(controls.alpha)
        return ext.pack_round_record(int(plant.round), float(plant.t), plant.q, plant.qd, leader.q, leader.qd,
                                     leader.qdd, measurements.offsets, measurements.cols, controls.flat,
                                     controls.p, controls.n_params,
                                     (fill.tobytes(), offsets.tobytes(), cols.tobytes(), vals.tobytes()),
                                     None if answered is None else np.ascontiguousarray(answered).tobytes())
    from zflock.core.outages import ANSWERED_KEY
    from zflock.core.record import make_record

    record = make_record(plant, leader, measurements, controls, faults)
    if answered is not None:
        record[ANSWERED_KEY] = answered
    return pack_record(record)


def _pack_alpha(alpha) -> dict:
    """A record's α (n, n+1) as the sparse array map

        {"nd": 1, "dtype": "<f8", "shape": [n, n+1], "sparse": "rows-fill",
         "fill": <n f8>, "offsets": <n+1 i8>, "cols": <E i8>, "vals": <E f8>}

    (zflock/core/record.py ``alpha_sparse``: row i−1's own entry α_ii stands for every
    entry with its bits, the others are listed): O(edges) bytes a round, not O(n²)."""
    a = np.asarray(alpha)
    fill, offsets, cols, vals = alpha_sparse(a)
    return {"nd": 1, "dtype": "<f8", "shape": list(a.shape), "sparse": "rows-fill",
            "fill": fill.astype(_F8, copy=False).tobytes(), "offsets": offsets.astype(_I8, copy=False).tobytes(),
            "cols": cols.astype(_I8, copy=False).tobytes(), "vals": vals.astype(_F8, copy=False).tobytes()}


def unpack_alpha(obj: Any, n: int) -> np.ndarray:
    """The dense (n, n+1) α of a record's sparse array map (``_pack_alpha``), every part
    checked at once (lengths, offsets from 0 non-decreasing to E, each row's columns
    ascending in 0..n without the row's own, finite values)."""
    if type(obj) is not dict or obj.get("sparse") != "rows-fill":
        raise WireError("record field 'alpha' is not a sparse array map")
    if obj.get("shape") != [n, n + 1] or obj.get("dtype") != "<f8":
        raise WireError(f"record field 'alpha' has shape {obj.get('shape')!r}, expected [{n}, {n + 1}]")
    parts = {}
    for name, dt in (("fill", _F8), ("offsets", _I8), ("cols", _I8), ("vals", _F8)):
        data = obj.get(name)
        if type(data) is not bytes or len(data) % 8:
            raise WireError(f"record field 'alpha' has no valid '{name}'")
        parts[name] = np.frombuffer(data, dtype=dt)
    fill, offsets, cols, vals = parts["fill"], parts["offsets"], parts["cols"], parts["vals"]
    from zflock.core import kernels

    if kernels.AVAILABLE:  # the same checks and the same α, in one compiled pass
        try:
            return kernels.alpha_dense_checked(fill, offsets, cols, vals, n)
        except ValueError as exc:
            text = str(exc)
            raise WireError("field 'alpha' holds a non-finite number" if text == "non-finite"
                            else f"record field 'alpha': {text}") from None
    E = len(cols)
    if len(fill) != n or len(offsets) != n + 1 or len(vals) != E:
        raise WireError("record field 'alpha': parts of inconsistent lengths")
    steps = np.diff(offsets)
    if offsets[0] != 0 or offsets[-1] != E or (steps < 0).any():
        raise WireError("record field 'alpha': offsets not rising from 0 to the entries")
    if E:
        rows = np.repeat(np.arange(n), steps)
        first = np.zeros(E, dtype=bool)
        first[offsets[:-1][steps > 0]] = True
        if (cols < 0).any() or (cols > n).any() or (cols == rows + 1).any() or (~first[1:] & (cols[1:] <= cols[:-1])).any():
            raise WireError("record field 'alpha': a row's columns are not ascending agent ids without its own")
    if not (np.isfinite(fill).all() and np.isfinite(vals).all()):
        raise WireError("field 'alpha' holds a non-finite number")
    return alpha_dense(fill, offsets, cols, vals)


_RECORD_SHAPES = {  # key -> shape given Dims
    "q": lambda d: (d.n, d.p), "qd": lambda d: (d.n, d.p),
    "q0": lambda d: (d.p,), "qd0": lambda d: (d.p,), "qdd0": lambda d: (d.p,),
    "u": lambda d: (d.n, d.p), "v": lambda d: (d.n, d.p), "v_dot": lambda d: (d.n, d.p),
    "s": lambda d: (d.n, d.p), "theta_hat": lambda d: (d.n, d.n_params),
    "alpha": lambda d: (d.n, d.n + 1), "beta": lambda d: (d.n,),
}


_RECORD_PLANS: dict = {}


def _record_plan(dims: Dims) -> tuple:
    """``(key, shape list, shape, bytes)`` of every float64 array a record of ``dims``
    carries, in the record's key order (α separately: sparse on the wire)."""
    plan = _RECORD_PLANS.get(dims)
    if plan is None:
        plan = []
        for key in STATE_KEYS + CONTROL_KEYS:
            shape = _RECORD_SHAPES[key](dims)
            plan.append((key, list(shape), shape, 8 * math.prod(shape)))
        plan = _RECORD_PLANS[dims] = tuple(plan)
    return plan


def _check_finite(keys: list, blocks: list) -> None:
    """One finiteness check over the float64 blocks of fields ``keys`` (in order); the
    first field holding a non-finite number is named."""
    if keys and _first_nonfinite(b"".join(blocks)) is not None:
        for key, data in zip(keys, blocks):
            if _first_nonfinite(data) is not None:
                raise WireError(f"field '{key}' holds a non-finite number")


def unpack_record(data: bytes, dims: Dims) -> dict:
    """Decode and validate one packed log record (keys, types, shapes, finite floats).
    Its arrays are read-only views of ``data`` (records are only read: logged, monitored).
    The arrays of the usual form (float64 of the expected shape) are checked for
    finiteness in one pass over all of them; the first problem in key order is the one
    reported, as when each was checked in turn."""
    try:
        raw = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # noqa: BLE001
        raise WireError(f"record is not msgpack ({type(exc).__name__})") from None
    if type(raw) is not dict:
        raise WireError("record is not a map")
    rec: dict = {}
    rec["k"] = _int(raw.get("k"), "k")
    rec["t"] = _float(raw.get("t"), "t")
    final = raw.get("final")
    if type(final) is not bool:
        raise WireError("record field 'final' is not a bool")
    rec["final"] = final
    keys: list = []  # fields taken on the fast path, not yet checked for finiteness
    blocks: list = []
    frombuffer = np.frombuffer
    for key, shape_list, shape, nbytes in _record_plan(dims):
        if final and key in CONTROL_KEYS:
            break
        value = raw.get(key)
        if type(value) is dict:
            blob = value.get("data")
            if (type(blob) is bytes and len(blob) == nbytes and value.get("dtype") == "<f8"
                    and value.get("shape") == shape_list and "sparse" not in value):
                keys.append(key)
                blocks.append(blob)
                arr = frombuffer(blob, dtype=_F8)
                rec[key] = arr.reshape(shape) if len(shape) != 1 else arr
                continue
        try:  # another form (α sparse, the usual case for α) or a malformed field
            if key == "alpha" and type(value) is dict and "sparse" in value:
                rec[key] = alpha = unpack_alpha(value, dims.n)
                alpha.setflags(write=False)  # read-only as the record's other arrays (and the batch decoder's α)
            else:  # (float64 only: these are the record's float quantities)
                rec[key] = unpack_array(value, key, shape, _FLOAT_DTYPES)
        except WireError:
            _check_finite(keys, blocks)  # an earlier field's problem comes first
            raise
    _check_finite(keys, blocks)
    nb = raw.get("neighbours")
    ok = type(nb) is list and len(nb) == dims.n and all(type(row) is list for row in nb)
    if ok:
        flat = list(chain.from_iterable(nb))
        ok = not flat or (set(map(type, flat)) == {int} and min(flat) >= 0 and max(flat) <= dims.n)
    if not ok:
        raise WireError("record field 'neighbours' is not n lists of agent ids")
    rec["neighbours"] = nb
    if not final and any(key in raw for key in OPTIONAL_KEYS):  # the optional fault keys, validated
        for key, (shape, dtype) in fault_key_shapes(dims.n, dims.p).items():
            if key in raw:
                rec[key] = _unpack_array_checked(raw[key], key, shape, {dtype: _RECORD_DTYPES[dtype]})
    for key, value in raw.items():  # keep extra fields a newer plant adds
        if key not in rec:
            rec[key] = value
    return rec


def unpack_records(packed: Sequence[bytes], dims: Dims, columns: dict | None = None) -> list:
    """``unpack_record`` of each record of a telemetry batch: the decoded dict, or the
    ``WireError`` it raises (the instance, in the batch's place).  With the kernels built,
    the records in the layout the plant's packer writes are decoded in one compiled pass
    (zflock/core/_kernels.pyx ``decode_records``: the same checks, the same dicts, their
    arrays read-only rows of one block per quantity of the batch); any other record — one
    to reject among them — goes through ``unpack_record``, which names the reason.

    ``columns``, if given, gets those blocks when every record of the batch was decoded
    so and none is final: key → array whose row j is record j's value, for each key all
    the records carry (orchestrator/runlog.py ``write_many`` stores them in one copy)."""
    ext = _codec()
    decode = getattr(ext, "decode_records", None) if ext is not None else None
    packed = list(packed)
    blocks: dict | None = {} if columns is not None else None
    out = decode(packed, dims.n, dims.p, dims.n_params, blocks) if decode is not None else [None] * len(packed)
    compiled = True
    for j, rec in enumerate(out):
        if rec is None:
            compiled = False
            try:
                out[j] = unpack_record(packed[j], dims)
            except WireError as exc:
                out[j] = exc
    if blocks and compiled and not any(rec["final"] for rec in out):
        m = len(out)
        columns.update((key, block) for key, block in blocks.items() if len(block) == m)
    return out


# ----------------------------------------------------------------------------- telemetry


@dataclass(frozen=True)
class TelemetryPart:
    k: int  # first round in the batch
    seq: int  # batch number, 0, 1, 2, ... per run
    part: int
    parts: int
    n_records: int
    last_k: int
    data: bytes


def encode_telemetry(packed_records: Sequence[bytes], first_k: int, last_k: int, seq: int,
                     run: str) -> list[bytes]:
    """A batch of packed records as one or more telemetry messages of ≤ PART_BYTES data."""
    blob = msgpack.packb(list(packed_records), use_bin_type=True)
    chunks = [blob[i:i + PART_BYTES] for i in range(0, len(blob), PART_BYTES)] or [b""]
    out = []
    for j, chunk in enumerate(chunks):
        msg = _header("telemetry", run, first_k, "plant", None)
        msg.update(seq=int(seq), part=j, parts=len(chunks), n_records=len(packed_records),
                   last_k=int(last_k), data=chunk)
        out.append(_pack(msg, limit=None))
    return out


def decode_telemetry_part(data: bytes, *, run: str) -> TelemetryPart:
    msg = _as_msg(data)
    _check(msg, "telemetry", run, "plant", None)
    parts = _int(msg.get("parts"), "parts", 1, 1 << 20)
    chunk = msg.get("data")
    if type(chunk) is not bytes or len(chunk) > PART_BYTES:
        raise WireError("telemetry part without valid 'data'")
    return TelemetryPart(
        k=msg["k"], seq=_int(msg.get("seq"), "seq"), part=_int(msg.get("part"), "part", 0, parts - 1),
        parts=parts, n_records=_int(msg.get("n_records"), "n_records"),
        last_k=_int(msg.get("last_k"), "last_k"), data=chunk,
    )


class TelemetryAssembler:
    """Rebuilds the plant's telemetry batches from their parts, and keeps what it hands on
    honest when another process publishes on the telemetry key too.

    The plant sends batches 0, 1, 2, ... in order, each in parts 0 .. parts−1.  ``feed``
    returns the batches that became complete and in sequence with it (several when it
    fills a gap), as ``(seq, records)``.  A part whose (batch, part) was taken already is a
    duplicate (counted) if its bytes are the same and a *conflict* if not: the first one is
    kept — without authentication nothing says which one is the plant's — and
    ``conflicts`` says so, so the run is not reported ok.  A batch still missing when
    ``hold`` later batches are complete is counted lost (``lost``) and skipped, so a lost
    batch costs its own rounds and no more; a part of it arriving after that is a conflict.
    Memory stays bounded: batches ``next_seq .. next_seq + 4·hold`` only, each of at most
    ``max_parts`` parts and ``max_records`` records (``Limits``)."""

    def __init__(self, max_parts: int = 1 << 20, max_records: int = 1 << 20, hold: int = 8):
        self.next_seq = 0
        self.last_k = -1
        self.hold = int(hold)
        self.max_parts, self.max_records = int(max_parts), int(max_records)
        self.duplicates = 0
        self.conflicts: list[str] = []
        self.lost: list[int] = []
        self._open: dict[int, dict] = {}  # seq -> {"parts", "n_records", "last_k", "k", "data": {part: bytes}}
        self._taken: dict[int, dict[int, bytes]] = {}  # released seq -> {part: digest}
        self._skipped: set[int] = set()

    @staticmethod
    def _digest(data: bytes) -> bytes:
        return hashlib.blake2b(data, digest_size=16).digest()

    def _conflict(self, text: str) -> None:
        if len(self.conflicts) < 100:
            self.conflicts.append(text)

    def feed(self, part: TelemetryPart) -> list[tuple[int, list[bytes]]]:
        seq, j = part.seq, part.part
        if seq < self.next_seq:
            taken = self._taken.get(seq)
            if taken is None:
                if seq in self._skipped:
                    self._conflict(f"part {j} of telemetry batch {seq} arrived after the batch was counted lost")
                else:
                    raise WireError(f"telemetry batch {seq} is too old to check (batch {self.next_seq} is next)")
            elif taken.get(j) == self._digest(part.data):
                self.duplicates += 1
            else:
                self._conflict(f"two different versions of part {j} of telemetry batch {seq} "
                               f"(rounds {part.k}..{part.last_k})")
            return []
        if seq > self.next_seq + 4 * self.hold:
            raise WireError(f"telemetry batch {seq} is too far ahead (batch {self.next_seq} is next)")
        if part.parts > self.max_parts or part.n_records > self.max_records:
            raise WireError(f"telemetry batch {seq} claims {part.parts} parts / {part.n_records} records; "
                            f"this run's batches have at most {self.max_parts} / {self.max_records}")
        batch = self._open.get(seq)
        if batch is None:
            batch = self._open[seq] = {"parts": part.parts, "n_records": part.n_records, "last_k": part.last_k,
                                       "k": part.k, "data": {}}
        elif (part.parts, part.n_records, part.last_k, part.k) != (batch["parts"], batch["n_records"],
                                                                   batch["last_k"], batch["k"]):
            self._conflict(f"two different headers for telemetry batch {seq}")
            return []
        have = batch["data"].get(j)
        if have is not None:
            if have == part.data:
                self.duplicates += 1
            else:
                self._conflict(f"two different versions of part {j} of telemetry batch {seq} "
                               f"(rounds {part.k}..{part.last_k})")
            return []
        batch["data"][j] = part.data
        return self._release()

    def _complete(self, seq: int) -> bool:
        b = self._open.get(seq)
        return b is not None and len(b["data"]) == b["parts"]

    def _release(self, final: bool = False) -> list[tuple[int, list[bytes]]]:
        out = []
        while True:
            if self._complete(self.next_seq):
                got = self._take(self.next_seq)
                if got is not None:
                    out.append((self.next_seq, got))
            elif final and any(s > self.next_seq for s in self._open) or (
                    sum(1 for s in self._open if s > self.next_seq and self._complete(s)) >= self.hold):
                self._open.pop(self.next_seq, None)
                self.lost.append(self.next_seq)
                self._skipped.add(self.next_seq)
            else:
                return out
            self.next_seq += 1
            self._taken.pop(self.next_seq - 4096, None)

    def _take(self, seq: int) -> list[bytes] | None:
        batch = self._open.pop(seq)
        parts = [batch["data"][j] for j in range(batch["parts"])]
        self._taken[seq] = {j: self._digest(d) for j, d in enumerate(parts)}
        try:
            items = msgpack.unpackb(b"".join(parts), raw=False)
        except Exception as exc:  # noqa: BLE001
            items = exc
        if type(items) is not list or len(items) != batch["n_records"] or not all(type(b) is bytes for b in items):
            self._conflict(f"telemetry batch {seq} does not decode to {batch['n_records']} packed records "
                           "(a part that is not the plant's?)")
            self.lost.append(seq)
            return None
        self.last_k = batch["last_k"]
        return items

    def finish(self, batches: int | None = None) -> list[tuple[int, list[bytes]]]:
        """At the end of the run: release what is complete, count what is missing as lost
        (up to ``batches``, the number the plant says it sent, when known)."""
        out = self._release(final=True)
        if self._open:  # an incomplete last batch
            last = max(self._open)
            self.lost.extend(range(self.next_seq, last + 1))
            self._skipped.update(range(self.next_seq, last + 1))
            self.next_seq = last + 1
        if batches is not None and self.next_seq < batches:
            self.lost.extend(range(self.next_seq, batches))
            self._skipped.update(range(self.next_seq, batches))
            self.next_seq = batches
        self._open.clear()
        return out


# ----------------------------------------------------------------------------- events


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


# ----------------------------------------------------------------------------- control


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


# ----------------------------------------------------------------------------- size limits


_BIG_K = 1 << 62  # the largest round / sequence number a header may carry: packed in 9 bytes
_EXTRA_BYTES = 256  # room for fields a newer sender adds (they are ignored, see above)


@dataclass(frozen=True)
class Limits:
    """The largest payload [bytes] of each message type of one run, checked on a payload's
    length before it is decoded or even copied out of Zenoh (zflock/net/inbox.py).

    Each is the length of the largest message this run's scenario can produce, encoded by
    the encoder above — every follower in range of every other and of the leader (a
    measurement of n neighbours), round and sequence numbers as large as a header allows,
    the round-0 scenario digest — plus ``_EXTRA_BYTES``.  A telemetry batch holds at most
    ``runtime.telemetry_batch_rounds`` records in at most ``telemetry_parts`` parts (its
    records sized for twice the base record and 4 KB, room for the optional per-round
    fields of zflock/core/record.py)."""

    meas: int
    ctrl: int
    leader_req: int
    leader_state: int
    telemetry: int  # one telemetry part
    telemetry_records: int  # records in one batch
    telemetry_parts: int  # parts of one batch
    event: int = MAX_EVENT_BYTES
    control: int = 0  # a pause / resume / step / pace control

    @classmethod
    def of(cls, sc, run: str) -> "Limits":
        key = (sc.digest, run, int(sc.n_followers), int(sc.dof), int(sc.model.n_params),
               int(sc.runtime.leader_batch_rounds), int(sc.runtime.telemetry_batch_rounds))
        got = _LIMITS.get(key)
        if got is None:
            if len(_LIMITS) > 8:
                _LIMITS.clear()
            got = _LIMITS[key] = cls._of(sc, run)
        return got

    @classmethod
    def _of(cls, sc, run: str) -> "Limits":
        dims = Dims.of(sc)
        n, p = dims.n, dims.p
        digest = sc.digest
        zeros = (0.0,) * p
        meas = Measurement(round=0, follower_id=n, q=zeros, qd=zeros, neighbour_ids=tuple(range(n)),
                           rel_q=(zeros,) * n, rel_qd=(zeros,) * n)
        out = AgentOutput(round=0, follower_id=n, u=zeros, v=zeros, v_dot=zeros, s=zeros,
                          theta_hat=(0.0,) * dims.n_params, alpha=(1.0,) * n + (0.0,), beta=0.0)  # every α_ij listed
        z = np.zeros(p)
        batch = [LeaderState(round=j, t=0.0, q=z, qd=z, qdd=z) for j in range(int(sc.runtime.leader_batch_rounds))]
        k_growth = 8  # round 0 packs k in 1 byte, the largest round in 9
        records = int(sc.runtime.telemetry_batch_rounds)
        part = encode_telemetry([b"\0" * PART_BYTES], _BIG_K, _BIG_K, _BIG_K, run)[0]
        record = _worst_record(dims)
        parts = -(-(records * (2 * record + 4096) + 16) // PART_BYTES)
        return cls(
            meas=len(encode_measurement(meas, run, digest)) + k_growth + _EXTRA_BYTES,
            ctrl=len(encode_output(out, run, digest)) + k_growth + _EXTRA_BYTES,
            leader_req=len(encode_leader_request(_BIG_K, run, MAX_LEADER_BATCH)) + _EXTRA_BYTES,
            leader_state=len(encode_leader_states(batch, run, digest)) + k_growth + _EXTRA_BYTES,
            telemetry=len(part) + 16 + _EXTRA_BYTES,
            telemetry_records=records,
            telemetry_parts=parts,
            control=max(len(encode_control("step", run=run, seq=_BIG_K, k=_BIG_K, rounds=MAX_STEP_ROUNDS)),
                        len(encode_control("pace", run=run, seq=_BIG_K, k=_BIG_K, pace=1.0 / 3.0))) + _EXTRA_BYTES,
        )


_LIMITS: dict = {}
"""Limits made, by scenario digest, run and sizes (the fork server makes a run's once)."""


def _worst_record(dims: Dims) -> int:
    """Packed size [bytes] of the largest log record of ``dims`` (every agent a neighbour,
    every α_ij moved)."""
    rec: dict = {"k": _BIG_K, "t": 0.0, "final": False}
    for key in STATE_KEYS + CONTROL_KEYS:
        rec[key] = np.zeros(_RECORD_SHAPES[key](dims))
    rec["alpha"] = np.ones(_RECORD_SHAPES["alpha"](dims))  # every α_ij listed but α_ii
    rec["alpha"][np.arange(dims.n), np.arange(1, dims.n + 1)] = 0.0
    rec["neighbours"] = [list(range(dims.n)) for _ in range(dims.n)]
    return len(pack_record(rec))
