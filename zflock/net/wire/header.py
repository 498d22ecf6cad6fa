"""The header every message starts with (wire schema v3): the version, ``WireError``, the
sizes a scenario fixes (``Dims``), packing and the checks common to every type, the
header prefixes a receiver screens raw payloads with, and printable texts."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import msgpack

from zflock.errors import ProtocolError

SCHEMA_VERSION = 3
"""v3: the ctrl message's α is sparse; v2: leader states in batches (docs/design.md, "Wire schema")."""
SUPPORTED_VERSIONS = frozenset({SCHEMA_VERSION})
MAX_MESSAGE_BYTES = 48_000
"""Largest non-telemetry message encoded (Zenoh's lowlatency transport has no
fragmentation, and a larger message is lost silently).  At p = 3 this allows ~990
neighbours per measurement."""
_BIG_K = 1 << 62  # the largest round / sequence number a header may carry: packed in 9 bytes


class WireError(ProtocolError):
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
    except Exception as exc:  # noqa: BLE001 — msgpack raises several unrelated types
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
    return data if isinstance(data, dict) else unpack(data)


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
