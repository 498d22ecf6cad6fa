"""Modelled impairments: what the scenario's ``[network]`` and ``[plant]`` tables do to
the plant's sensing and actuation, as pure, seeded functions.

The paper's theorems assume perfect one-hop sensing; these models degrade it as a real
inter-spacecraft link does.  They act inside the plant's step functions (plant/dynamics.py
``sense`` and ``plant_step``), never in the transport, so a run stays a function of its
scenario and the in-process run equals the distributed one bit for bit.  The follower is
told nothing.  A *link* (i, j) is follower i's relative measurement of agent j (directed,
0 = leader); its measurement of round k is a *candidate* when the pair was within R then.

* loss: independent (``network.drop_probability`` p) or in Gilbert–Elliott bursts of mean
  length ``network.burst_mean_rounds`` (stationary loss rate p; a chain advances only on
  its link's candidate rounds, by its exact multi-round transition);
* delay: a relative measurement of round k − a, a = ``delay_rounds`` + a uniform
  0..``delay_jitter_rounds`` per link and round (the own state is never delayed);
* noise: Gaussian, per component, on the own state and every delivered relative state;
* saturation (``plant.u_max_N``, ``plant.u_saturation``): per axis or on the norm.

Round 0 is delivered whole (it fixes every pair's potential family).  Every draw is a
counter-based hash of (seed, purpose, link, round, draw) — SplitMix64 keys per link, no
generator state — so adding a follower changes no other link's draws and nothing depends
on the order of the draws.  What each does to a follower's law: docs/robustness.md.
More: docs/robustness.md, 'The impairments in the model'.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from zflock.core.scenario import NetworkSpec, PlantSpec

LOSS, AGE, NOISE = 1, 2, 3
"""Purposes of the random streams (each keys its own table)."""

_GOLDEN = 0x9E3779B97F4A7C15
_MASK = (1 << 64) - 1
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 1.0 / (1 << 53)
_DRAWS_PER_ROUND = 64  # c = 0..63: the sub-draws of one link and round (2p ≤ 64)
_ROUND_SALT = 0x6A09E667F3BCC909


def mix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser on uint64 words (wrapping arithmetic): a bijection whose
    outputs pass BigCrush for consecutive inputs."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _mix_int(x: int) -> int:
    """``mix64`` of one Python int (exact, no numpy scalar overflow warnings)."""
    x &= _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def link_keys(seed: int, purpose: int, n: int) -> np.ndarray:
    """(n, n+1) uint64: the key of link (i, j) at [i−1, j] for one purpose; it depends
    on (seed, purpose, i, j) only."""
    base = _mix_int(_mix_int(seed * _GOLDEN + 1) ^ (purpose * _GOLDEN))
    i = np.arange(1, n + 1, dtype=np.uint64)[:, None]
    j = np.arange(0, n + 1, dtype=np.uint64)[None, :]
    ids = (i << np.uint64(32)) | j
    keys = mix64(np.uint64(base) + ids * np.uint64(_GOLDEN))
    keys.setflags(write=False)
    return keys


def _round_words(k: int, count: int) -> np.ndarray:
    """h(k, c) for c = 0..count−1 (uint64)."""
    return np.array([_mix_int(_ROUND_SALT + (_DRAWS_PER_ROUND * k + c) * _GOLDEN) for c in range(count)],
                    dtype=np.uint64)


def uniforms(keys: np.ndarray, k: int, count: int = 1) -> np.ndarray:
    """Uniforms in [0, 1) of the given links (``keys``, shape (m,)) at round k: shape
    (m,) for ``count`` = 1, else (m, count) for the sub-draws c = 0..count−1."""
    words = _round_words(k, count)
    z = mix64(keys ^ words[0]) if count == 1 else mix64(keys[:, None] ^ words[None, :])
    return (z >> _S11) * _TO_UNIT


def normal_pairs(keys: np.ndarray, k: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Two (m, count) arrays of independent standard normals for the given links at round
    k, by Box–Muller on 2·count uniforms (sub-draws 0..count−1 the radii, count..2count−1
    the angles): ρ cos φ and ρ sin φ."""
    u = uniforms(keys, k, 2 * count)
    radius = np.sqrt(-2.0 * np.log1p(-u[:, :count]))  # 1 − u ∈ (0, 1]
    angle = (2.0 * np.pi) * u[:, count:]
    return radius * np.cos(angle), radius * np.sin(angle)


@dataclass(frozen=True)
class LinkModel:
    """``[network]`` ready for the plant: its numbers and the link keys of n followers."""

    n: int
    spec: NetworkSpec
    keys_loss: np.ndarray | None  # (n, n+1) uint64, or None when nothing is lost
    keys_age: np.ndarray | None  # when delays jitter
    keys_noise: np.ndarray | None  # when there is noise
    burst: tuple[float, float] | None  # Gilbert–Elliott (π = p, λ = 1 − r − s), or None

    @classmethod
    def of(cls, spec: NetworkSpec, n: int) -> "LinkModel | None":
        """None when the scenario has no impairment (perfect links)."""
        if not spec.impaired:
            return None
        seed = 0 if spec.seed is None else spec.seed
        p = spec.drop_probability
        burst = None
        if spec.burst_mean_rounds is not None and p > 0:
            r = 1.0 / spec.burst_mean_rounds
            s = r * p / (1.0 - p)
            burst = (p, 1.0 - r - s)
        noisy = spec.noise_position_m > 0 or spec.noise_velocity_m_s > 0
        return cls(n=n, spec=spec, keys_loss=link_keys(seed, LOSS, n) if p > 0 else None,
                   keys_age=link_keys(seed, AGE, n) if spec.delay_jitter_rounds > 0 else None,
                   keys_noise=link_keys(seed, NOISE, n) if noisy else None, burst=burst)

    @property
    def own_noise_keys(self) -> np.ndarray:
        """(n,) the keys of the followers' own-state noise: the diagonal (i, i)."""
        if self.keys_noise is None:
            raise ValueError("a link model without measurement noise has no noise keys")
        ids = np.arange(self.n)
        return self.keys_noise[ids, ids + 1]

    @property
    def max_age(self) -> int:
        """Oldest round a measurement can be of, in rounds before the current one."""
        return self.spec.delay_rounds + self.spec.delay_jitter_rounds


class Snapshot(NamedTuple):
    """The true state of one round as the delayed measurements need it."""

    x_all: np.ndarray  # (n+1, 2p): [q | q̇] of every agent, row = agent id (0 = leader)
    A: np.ndarray  # (n, n+1) bool proximity adjacency


@dataclass(frozen=True)
class SensingState:
    """What the impaired sensing step carries from one round to the next (a value: the
    step returns a new one and never changes this).  ``round`` is the round it expects."""

    round: int
    history: tuple = ()  # the last ≤ max_age Snapshots, oldest first (delays only)
    bad: np.ndarray | None = None  # (n, n+1) bool: each Gilbert–Elliott chain's state ...
    since: np.ndarray | None = None  # (n, n+1) int64: ... at this round (−1: never advanced)


def sensing_state_init(model: LinkModel | None) -> SensingState | None:
    if model is None:
        return None
    if model.burst is None:
        return SensingState(round=0)
    shape = (model.n, model.n + 1)
    return SensingState(round=0, bad=np.zeros(shape, dtype=bool), since=np.full(shape, -1, dtype=np.int64))


def gilbert_elliott_lost(model: LinkModel, state: SensingState, rows: np.ndarray, cols: np.ndarray,
                         u: np.ndarray, k: int) -> tuple[np.ndarray, SensingState]:
    """Advance the chains of candidate links (rows, cols) to round k with their uniforms
    ``u``; returns which are lost (in Bad) and the state with the chains updated."""
    if model.burst is None or state.bad is None or state.since is None:
        raise ValueError("Gilbert–Elliott losses need a burst model and its chains' state (sensing_state_init)")
    pi, lam = model.burst
    since = state.since[rows, cols]
    g = (k - since).astype(float)
    prev = state.bad[rows, cols].astype(float)
    p_bad = np.where(since < 0, pi, pi + (prev - pi) * np.power(lam, g))
    lost = u < p_bad
    bad, new_since = state.bad.copy(), state.since.copy()
    bad[rows, cols] = lost
    new_since[rows, cols] = k
    return lost, SensingState(round=state.round, history=state.history, bad=bad, since=new_since)


def saturate(u: np.ndarray, spec: PlantSpec) -> tuple[np.ndarray, np.ndarray]:
    """(u applied, saturated (n,) bool): ``u`` (n, p) limited as ``spec`` says.  Rows
    within the limit are returned unchanged, bit for bit."""
    u_max = spec.u_max_N
    if u_max is None:
        raise ValueError("saturate needs plant.u_max_N set")
    if spec.u_saturation == "axis":
        over = np.abs(u) > u_max
        saturated = over.any(axis=1)
        applied = np.where(over, np.copysign(u_max, u), u) if saturated.any() else u
    else:
        norm = np.sqrt(np.einsum("ij,ij->i", u, u))
        saturated = norm > u_max
        applied = u
        if saturated.any():
            applied = u.copy()
            applied[saturated] = u[saturated] * (u_max / norm[saturated])[:, None]
    return applied, saturated


# ----------------------------------------------------------------------------- the record

SENSING_KEYS = ("delivered", "dropped", "delayed", "noisy")
"""Optional per-round record keys of an impaired sensing step (present iff the scenario's
``[network]`` impairs anything):

    delivered (n, n+1) bool   a_ij of the graph follower i used: its measurement's neighbours
    dropped   (n, n+1) bool   candidate measurements lost this round
    delayed   (n,) int64      how many of follower i's delivered relative measurements are
                              of an earlier round
    noisy     (n,) bool       follower i's measurement carried noise
"""
ACTUATION_KEYS = ("saturated", "u_applied")
"""Optional per-round record keys when ``plant.u_max_N`` is set:

    saturated (n,) bool       follower i's commanded u was beyond the limit
    u_applied (n, p)          the input the plant integrated (``u`` stays the commanded one)
"""
OUTAGE_KEYS = ("answered",)
"""Optional per-round record key of a run whose ``runtime.on_follower_loss`` is not
"abort" (zflock/core/outages.py): answered (n,) bool, follower i's answer was used."""
FAULT_KEYS = SENSING_KEYS + ACTUATION_KEYS


def fault_key_shapes(n: int, p: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """key → (shape, dtype string) of every optional fault key of a record."""
    return {"delivered": ((n, n + 1), "|b1"), "dropped": ((n, n + 1), "|b1"), "delayed": ((n,), "<i8"),
            "noisy": ((n,), "|b1"), "saturated": ((n,), "|b1"), "u_applied": ((n, p), "<f8"),
            "answered": ((n,), "|b1")}


class RoundFaults(NamedTuple):
    """What the sensing step of one round tells the log record beyond the measurements:
    the true graph's neighbour lists when the measurements differ from it, the sensing
    fields (``SENSING_KEYS``) and the actuator limit, which adds ``ACTUATION_KEYS`` once
    the round's commanded u is known."""

    adjacency: np.ndarray | None  # Ḡ(t_k) (n, n+1) bool (None: the measurements' own ids are Ḡ(t_k))
    fields: dict | None
    plant: PlantSpec | None  # with u_max_N set, or None

    def neighbours(self) -> list | None:
        """Ḡ(t_k) as the record's ``neighbours`` (n sorted lists of ints), or None."""
        if self.adjacency is None:
            return None
        return [np.flatnonzero(row).tolist() for row in self.adjacency]

    def record_fields(self, u: np.ndarray) -> dict:
        out = dict(self.fields) if self.fields else {}
        if self.plant is not None:
            applied, saturated = saturate(np.asarray(u, dtype=float), self.plant)
            out["saturated"] = saturated
            out["u_applied"] = np.array(applied, dtype=float)
        return out


# ----------------------------------------------------------------------------- counting


class FaultTally:
    """The run's fault counts from its per-round fault keys (stacked arrays with a
    leading round axis; ``add`` may be called chunk by chunk, the counts are sums).

    Per follower i (lists, index i−1) and in total:
        dropped           relative measurements lost
        rounds_with_drop  rounds in which at least one was lost
        delayed           relative measurements delivered from an earlier round
        rounds_delayed    rounds in which at least one was
        noisy_rounds      rounds whose measurement carried noise
        saturated_rounds  rounds whose commanded u was beyond u_max
    and ``drop_rate`` = dropped / (dropped + delivered) over the run (the empirical loss
    rate of candidate measurements)."""

    def __init__(self, n: int):
        self.n = n
        self.rounds = 0
        self._sensing = False
        self._actuation = False
        z = lambda: np.zeros(n, dtype=np.int64)  # noqa: E731
        self.dropped, self.rounds_with_drop, self.delayed, self.rounds_delayed = z(), z(), z(), z()
        self.noisy_rounds, self.saturated_rounds, self.delivered = z(), z(), z()

    def add(self, arrays: dict) -> None:
        """Count one chunk: ``arrays`` maps record keys to arrays with a leading axis of
        the chunk's rounds (keys a run does not have are absent)."""
        K = None
        if "dropped" in arrays:
            self._sensing = True
            dropped = np.asarray(arrays["dropped"]).sum(axis=2)
            delayed = np.asarray(arrays["delayed"])
            K = dropped.shape[0]
            self.dropped += dropped.sum(axis=0)
            self.rounds_with_drop += (dropped > 0).sum(axis=0)
            self.delivered += np.asarray(arrays["delivered"]).sum(axis=(0, 2))
            self.delayed += delayed.sum(axis=0)
            self.rounds_delayed += (delayed > 0).sum(axis=0)
            self.noisy_rounds += np.asarray(arrays["noisy"]).sum(axis=0)
        if "saturated" in arrays:
            self._actuation = True
            saturated = np.asarray(arrays["saturated"])
            K = saturated.shape[0]
            self.saturated_rounds += saturated.sum(axis=0)
        if K is not None:
            self.rounds += K

    @property
    def any(self) -> bool:
        return self._sensing or self._actuation

    def summary(self) -> dict:
        per: dict[str, list] = {}
        out: dict = {"rounds": self.rounds}
        names = []
        if self._sensing:
            names += ["dropped", "rounds_with_drop", "delayed", "rounds_delayed", "noisy_rounds"]
            lost, got = int(self.dropped.sum()), int(self.delivered.sum())
            out["measurements_delivered"] = got
            out["drop_rate"] = lost / (lost + got) if lost + got else 0.0
        if self._actuation:
            names.append("saturated_rounds")
        for name in names:
            per[name] = getattr(self, name).tolist()
        out["totals"] = {name: int(sum(per[name])) for name in names}
        out["per_follower"] = per
        return out
