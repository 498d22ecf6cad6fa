"""Scenarios: a TOML file validated at load time into a frozen ``Scenario``.

Everything that changes a result is a field here (SPEC.md: "A scenario is data").  A bad
field fails at load with ``ScenarioError`` naming the field path and the value, and an
unknown key fails too, so a typo never silently falls back to a default.

File layout (see the shipped ``zflock/scenarios/*.toml`` for complete examples)::

    [scenario]  name, description, duration_s, dt_s, plant_substeps
    [model]     kind = "lvlh" | "double_integrator" | "damped_point_mass", + its parameters
    [graph]     sensing_radius_m (R), collision_distance_m (closer than this is a collision)
    [potential] kind = "paper" | "smooth", d_bar_m, k_far, k_barrier, wavenumber_rad_per_m
    [law]       kind = "A" | "B" | "C"; gamma (A), alpha (B), gamma1, gamma2 (C), Gamma (Γ_i),
                sign = "sgn" | "tanh", tanh_gain (k in tanh(k·)), deadzone
    [init]      defaults for every follower's controller state: v0_m_s, theta_hat0, alpha0, beta0
    [leader]    kind = "constant" | "sinusoid" | "waypoints", q0_m, + its parameters
    [runtime]   round_timeout_s, startup_timeout_s, telemetry_batch_rounds, leader_batch_rounds
    [[followers]]  id, q0_m, qd0_m_s, theta (true, plant only); optional per-follower
                   Gamma, gamma1, gamma2, theta_hat0, v0_m_s, alpha0, beta0

Overrides from the command line (``--set law.gamma=0.05``, ``--set followers.2.theta=[40.0]``,
``--duration``, ``--dt``) are applied to the raw table before validation, so an override is
validated exactly like the file.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from zflock.core.models import MODEL_KINDS, LagrangeModel, make_model
from zflock.core.potentials import POTENTIAL_KINDS, PotentialError


class ScenarioError(ValueError):
    """A scenario field is missing, unknown or out of range.  ``field`` is its dotted path."""

    def __init__(self, field_path: str, value: Any, reason: str):
        self.field = field_path
        self.value = value
        super().__init__(f"scenario field '{field_path}' = {value!r}: {reason}")


# ----------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class LawSpec:
    """Control law A, B or C of SPEC.md and its common gains."""

    kind: str  # "A" | "B" | "C"
    gamma: float  # γ, law A velocity-matching gain
    alpha: float  # α, law B gain
    sign: str  # "sgn" | "tanh"
    tanh_gain: float  # k in tanh(k ·)
    deadzone: float  # law C: no gain growth while the 1-norm on the RHS is below this


@dataclass(frozen=True)
class LeaderSpec:
    """The leader's motion.  ``constant``: q̇0 = velocity.  ``sinusoid``: componentwise
    q̇0_c(t) = offset_c + amplitude_c · sin(2π t / period + phase_c).  ``waypoints``: a C²
    cubic spline through (times_s, positions_m), zero velocity at both ends, then at rest."""

    kind: str
    q0_m: np.ndarray
    velocity_m_s: np.ndarray | None = None
    amplitude_m_s: np.ndarray | None = None
    phase_rad: np.ndarray | None = None
    offset_m_s: np.ndarray | None = None
    period_s: float | None = None
    times_s: np.ndarray | None = None
    positions_m: np.ndarray | None = None


@dataclass(frozen=True)
class FollowerSpec:
    """Follower i: its true initial state and parameters (plant only) and its controller's
    gains and initial values (agent only)."""

    id: int
    q0_m: np.ndarray  # (p,)
    qd0_m_s: np.ndarray  # (p,)
    theta: np.ndarray  # (pθ,) true parameters — plant only
    theta_hat0: np.ndarray  # (pθ,) θ̂_i(0)
    v0_m_s: np.ndarray  # (p,) v_i(0)
    Gamma: np.ndarray  # (pθ, pθ) Γ_i, symmetric positive definite
    gamma1: float  # γ_1i (law C)
    gamma2: float  # γ_2i (law C)
    alpha0: float  # α_ij(0) for every j (law C)
    beta0: float  # β_i(0) (law C)


@dataclass(frozen=True)
class RuntimeSpec:
    round_timeout_s: float  # the plant gives up on a silent process after this long
    startup_timeout_s: float  # every process must be ready within this long
    telemetry_batch_rounds: int  # rounds per telemetry message to the orchestrator
    leader_batch_rounds: int  # leader states per leader/state message (the plant asks a batch ahead)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    dt_s: float
    plant_substeps: int
    model: LagrangeModel
    sensing_radius_m: float
    collision_distance_m: float  # two agents closer than this have collided (0: only d = 0)
    potential: Any  # PaperPotential | SmoothPotential
    law: LawSpec
    leader: LeaderSpec
    followers: tuple[FollowerSpec, ...]
    runtime: RuntimeSpec
    raw_json: str = field(repr=False)  # the validated raw table, canonical JSON

    @property
    def rounds(self) -> int:
        """Number of control rounds k = 0 .. rounds−1."""
        return int(round(self.duration_s / self.dt_s))

    @property
    def n_followers(self) -> int:
        return len(self.followers)

    @property
    def dof(self) -> int:
        return self.model.dof

    @property
    def raw(self) -> dict:
        return json.loads(self.raw_json)

    @cached_property
    def digest(self) -> str:
        """sha256 of the resolved scenario: processes of one run must agree on it."""
        return hashlib.sha256(self.raw_json.encode()).hexdigest()[:16]

    def follower(self, i: int) -> FollowerSpec:
        return self.followers[i - 1]


# ----------------------------------------------------------------------------- loading

_SCHEMA: dict[str, set[str]] = {
    "scenario": {"name", "description", "duration_s", "dt_s", "plant_substeps"},
    "model": {"kind", "mu_m3_s2", "r0_m", "dof"},
    "graph": {"sensing_radius_m", "collision_distance_m"},
    "potential": {"kind", "d_bar_m", "k_far", "k_barrier", "wavenumber_rad_per_m"},
    "law": {"kind", "gamma", "alpha", "gamma1", "gamma2", "Gamma", "sign", "tanh_gain", "deadzone"},
    "init": {"v0_m_s", "theta_hat0", "alpha0", "beta0"},
    "leader": {
        "kind", "q0_m", "velocity_m_s", "amplitude_m_s", "phase_rad", "offset_m_s", "period_s",
        "times_s", "positions_m",
    },
    "runtime": {"round_timeout_s", "startup_timeout_s", "telemetry_batch_rounds", "leader_batch_rounds"},
}
_FOLLOWER_KEYS = {"id", "q0_m", "qd0_m_s", "theta", "Gamma", "gamma1", "gamma2", "theta_hat0", "v0_m_s", "alpha0", "beta0"}

_LAW_ONLY: dict[str, tuple[str, str]] = {
    # field -> (the laws that read it, what it is); a field set for another law is an error,
    # so an override the chosen law never reads cannot pass for one that changed the run
    # (agent/law.py).  Every other law and init field (Gamma, v0_m_s, theta_hat0) serves all three.
    "gamma": ("A", "law A's velocity-matching gain γ"),
    "alpha": ("B", "law B's gain α"),
    "gamma1": ("C", "law C's adaptation gain γ_1i of α_ij"),
    "gamma2": ("C", "law C's adaptation gain γ_2i of β_i"),
    "deadzone": ("C", "law C's dead-zone on the growth of α_ij and β_i"),
    "alpha0": ("C", "law C's initial gain α_ij(0)"),
    "beta0": ("C", "law C's initial gain β_i(0)"),
    "sign": ("BC", "the sign function sgn of laws B and C"),
    "tanh_gain": ("BC", "k in tanh(k ·), the smooth sgn of laws B and C"),
}


def _check_law_fields(path: str, tab: dict, kind: str, sign: str | None = None) -> None:
    """Each field of ``tab`` that law ``kind`` never reads fails, naming the law."""
    for key in sorted(tab):
        if key in _LAW_ONLY and kind not in _LAW_ONLY[key][0]:
            raise ScenarioError(f"{path}.{key}", tab[key], f"does not apply to law {kind} (it is {_LAW_ONLY[key][1]})")
    if sign is not None and sign != "tanh" and "tanh_gain" in tab:
        raise ScenarioError(f"{path}.tanh_gain", tab["tanh_gain"],
                            f"applies only with law.sign = 'tanh' (law.sign is {sign!r})")


def _num(path: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(path, value, "must be a number")
    x = float(value)
    if not math.isfinite(x):
        raise ScenarioError(path, value, "must be finite")
    if positive and not x > 0:
        raise ScenarioError(path, value, "must be > 0")
    if nonneg and not x >= 0:
        raise ScenarioError(path, value, "must be >= 0")
    return x


MAX_LEADER_BATCH = 256
"""Largest ``runtime.leader_batch_rounds``: 256 states of p = 3 are ~19 KB on the wire
(zflock.net.wire.MAX_MESSAGE_BYTES is 48 KB)."""


def _int(path: str, value: Any, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(path, value, "must be an integer")
    if value < minimum:
        raise ScenarioError(path, value, f"must be >= {minimum}")
    return int(value)


def _vec(path: str, value: Any, length: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(path, value, f"must be a list of {length} numbers") from None
    if arr.shape != (length,):
        raise ScenarioError(path, value, f"must be a list of {length} numbers")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(path, value, "must be finite")
    arr.setflags(write=False)
    return arr


def _gain_matrix(path: str, value: Any, n: int) -> np.ndarray:
    """Γ as a scalar (Γ = value · I), a list (diagonal) or an n×n matrix; must be SPD."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        mat = float(value) * np.eye(n)
    else:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(path, value, "must be a number, a diagonal list or a matrix") from None
        if arr.shape == (n,):
            mat = np.diag(arr)
        elif arr.shape == (n, n):
            mat = arr
        else:
            raise ScenarioError(path, value, f"must be a number, a list of {n} or an {n}x{n} matrix")
    if not np.all(np.isfinite(mat)) or not np.allclose(mat, mat.T):
        raise ScenarioError(path, value, "must be finite and symmetric")
    if np.linalg.eigvalsh(mat).min() <= 0:
        raise ScenarioError(path, value, "must be positive definite")
    mat = np.array(mat)
    mat.setflags(write=False)
    return mat


def _table(raw: dict, name: str, required: bool = True) -> dict:
    tab = raw.get(name)
    if tab is None:
        if required:
            raise ScenarioError(name, None, "table is missing")
        return {}
    if not isinstance(tab, dict):
        raise ScenarioError(name, tab, "must be a table")
    unknown = set(tab) - _SCHEMA[name]
    if unknown:
        key = sorted(unknown)[0]
        raise ScenarioError(f"{name}.{key}", tab[key], f"unknown key (known: {', '.join(sorted(_SCHEMA[name]))})")
    return tab


def _require(tab: dict, section: str, key: str) -> Any:
    if key not in tab:
        raise ScenarioError(f"{section}.{key}", None, "is required")
    return tab[key]


def scenario_from_dict(raw: dict) -> Scenario:
    """Validate a raw scenario table (as parsed from TOML) into a frozen ``Scenario``."""
    raw = copy.deepcopy(raw)
    unknown = set(raw) - set(_SCHEMA) - {"followers"}
    if unknown:
        key = sorted(unknown)[0]
        raise ScenarioError(key, raw[key], f"unknown table (known: {', '.join(sorted(_SCHEMA) + ['followers'])})")

    top = _table(raw, "scenario")
    name = _require(top, "scenario", "name")
    if not isinstance(name, str) or not name:
        raise ScenarioError("scenario.name", name, "must be a non-empty string")
    description = top.get("description", "")
    duration_s = _num("scenario.duration_s", _require(top, "scenario", "duration_s"), positive=True)
    dt_s = _num("scenario.dt_s", _require(top, "scenario", "dt_s"), positive=True)
    if dt_s > duration_s:
        raise ScenarioError("scenario.dt_s", dt_s, f"must not exceed scenario.duration_s = {duration_s}")
    substeps = _int("scenario.plant_substeps", top.get("plant_substeps", 1), minimum=1)

    mtab = _table(raw, "model")
    mkind = _require(mtab, "model", "kind")
    if mkind not in MODEL_KINDS:
        raise ScenarioError("model.kind", mkind, f"unknown model (known: {', '.join(sorted(MODEL_KINDS))})")
    accepted = [f.name for f in dataclasses.fields(MODEL_KINDS[mkind]) if f.init]
    for key in sorted(set(mtab) - {"kind"} - set(accepted)):
        raise ScenarioError(f"model.{key}", mtab[key], f"does not apply to model '{mkind}' "
                            f"(its fields: {', '.join(accepted) if accepted else 'none'})")
    try:
        model = make_model(mkind, **{k: v for k, v in mtab.items() if k != "kind"})
    except (TypeError, ValueError) as exc:
        raise ScenarioError("model", {k: v for k, v in mtab.items()}, str(exc)) from None
    p, ptheta = model.dof, model.n_params

    gtab = _table(raw, "graph")
    R = _num("graph.sensing_radius_m", _require(gtab, "graph", "sensing_radius_m"), positive=True)
    collision_m = _num("graph.collision_distance_m", gtab.get("collision_distance_m", 0.0), nonneg=True)
    if collision_m >= R:
        raise ScenarioError("graph.collision_distance_m", collision_m, f"must be below graph.sensing_radius_m = {R}")

    ptab = _table(raw, "potential")
    pkind = ptab.get("kind", "paper")
    if pkind not in POTENTIAL_KINDS:
        raise ScenarioError("potential.kind", pkind, f"unknown potential (known: {', '.join(POTENTIAL_KINDS)})")
    pargs = {k: _num(f"potential.{k}", v, positive=True) for k, v in ptab.items() if k != "kind"}
    if pkind == "smooth" and "wavenumber_rad_per_m" in pargs:
        raise ScenarioError("potential.wavenumber_rad_per_m", pargs["wavenumber_rad_per_m"], "applies to kind 'paper' only")
    try:
        potential = POTENTIAL_KINDS[pkind](sensing_radius_m=R, **pargs)
    except PotentialError as exc:
        raise ScenarioError("potential", ptab, str(exc)) from None

    ltab = _table(raw, "law")
    lkind = _require(ltab, "law", "kind")
    if lkind not in ("A", "B", "C"):
        raise ScenarioError("law.kind", lkind, "must be 'A', 'B' or 'C'")
    if lkind == "A":
        _require(ltab, "law", "gamma")
    if lkind == "B":
        _require(ltab, "law", "alpha")
    if lkind == "C":
        _require(ltab, "law", "gamma1")
        _require(ltab, "law", "gamma2")
    sign = ltab.get("sign", "sgn")
    _check_law_fields("law", ltab, lkind, sign)
    if sign not in ("sgn", "tanh"):
        raise ScenarioError("law.sign", sign, "must be 'sgn' or 'tanh'")
    law = LawSpec(
        kind=lkind,
        gamma=_num("law.gamma", ltab.get("gamma", 0.0), nonneg=True),
        alpha=_num("law.alpha", ltab.get("alpha", 0.0), nonneg=True),
        sign=sign,
        tanh_gain=_num("law.tanh_gain", ltab.get("tanh_gain", 1000.0), positive=True),
        deadzone=_num("law.deadzone", ltab.get("deadzone", 0.0), nonneg=True),
    )
    law_gamma1 = ltab.get("gamma1", 0.0)
    law_gamma2 = ltab.get("gamma2", 0.0)
    law_Gamma = _require(ltab, "law", "Gamma")

    itab = _table(raw, "init", required=False)
    _check_law_fields("init", itab, lkind)
    init_defaults = {
        "v0_m_s": itab.get("v0_m_s", [0.0] * p),
        "theta_hat0": itab.get("theta_hat0", [0.0] * ptheta),
        "alpha0": itab.get("alpha0", 0.0),
        "beta0": itab.get("beta0", 0.0),
    }

    leader = _leader_spec(_table(raw, "leader"), p)

    rtab = _table(raw, "runtime", required=False)
    runtime = RuntimeSpec(
        round_timeout_s=_num("runtime.round_timeout_s", rtab.get("round_timeout_s", 10.0), positive=True),
        startup_timeout_s=_num("runtime.startup_timeout_s", rtab.get("startup_timeout_s", 60.0), positive=True),
        telemetry_batch_rounds=_int("runtime.telemetry_batch_rounds", rtab.get("telemetry_batch_rounds", 50), minimum=1),
        leader_batch_rounds=_int("runtime.leader_batch_rounds", rtab.get("leader_batch_rounds", 16), minimum=1),
    )
    if runtime.leader_batch_rounds > MAX_LEADER_BATCH:
        raise ScenarioError("runtime.leader_batch_rounds", runtime.leader_batch_rounds,
                            f"must be <= {MAX_LEADER_BATCH} (one leader/state message must stay below Zenoh's frame)")

    flist = raw.get("followers")
    if not isinstance(flist, list) or not flist:
        raise ScenarioError("followers", flist, "must be a non-empty array of tables [[followers]]")
    followers = []
    for idx, ftab in enumerate(flist):
        path = f"followers[{idx}]"
        if not isinstance(ftab, dict):
            raise ScenarioError(path, ftab, "must be a table")
        unknown = set(ftab) - _FOLLOWER_KEYS
        if unknown:
            key = sorted(unknown)[0]
            raise ScenarioError(f"{path}.{key}", ftab[key], f"unknown key (known: {', '.join(sorted(_FOLLOWER_KEYS))})")
        fid = _int(f"{path}.id", _require(ftab, path, "id"), minimum=1)
        if fid != idx + 1:
            raise ScenarioError(f"{path}.id", fid, f"followers must be numbered 1..n in order; expected {idx + 1}")
        path = f"followers.{fid}"
        _check_law_fields(path, ftab, lkind)
        followers.append(
            FollowerSpec(
                id=fid,
                q0_m=_vec(f"{path}.q0_m", _require(ftab, path, "q0_m"), p),
                qd0_m_s=_vec(f"{path}.qd0_m_s", ftab.get("qd0_m_s", [0.0] * p), p),
                theta=_positive_params(f"{path}.theta", _require(ftab, path, "theta"), ptheta),
                theta_hat0=_vec(f"{path}.theta_hat0", ftab.get("theta_hat0", init_defaults["theta_hat0"]), ptheta),
                v0_m_s=_vec(f"{path}.v0_m_s", ftab.get("v0_m_s", init_defaults["v0_m_s"]), p),
                Gamma=_gain_matrix(f"{path}.Gamma" if "Gamma" in ftab else "law.Gamma", ftab.get("Gamma", law_Gamma), ptheta),
                gamma1=_num(f"{path}.gamma1" if "gamma1" in ftab else "law.gamma1", ftab.get("gamma1", law_gamma1), nonneg=True),
                gamma2=_num(f"{path}.gamma2" if "gamma2" in ftab else "law.gamma2", ftab.get("gamma2", law_gamma2), nonneg=True),
                alpha0=_num(f"{path}.alpha0" if "alpha0" in ftab else "init.alpha0", ftab.get("alpha0", init_defaults["alpha0"]), nonneg=True),
                beta0=_num(f"{path}.beta0" if "beta0" in ftab else "init.beta0", ftab.get("beta0", init_defaults["beta0"]), nonneg=True),
            )
        )
    _check_geometry(followers, leader)

    return Scenario(
        name=name,
        description=str(description),
        duration_s=duration_s,
        dt_s=dt_s,
        plant_substeps=substeps,
        model=model,
        sensing_radius_m=R,
        collision_distance_m=collision_m,
        potential=potential,
        law=law,
        leader=leader,
        followers=tuple(followers),
        runtime=runtime,
        raw_json=json.dumps(raw, sort_keys=True, separators=(",", ":")),
    )


def _positive_params(path: str, value: Any, n: int) -> np.ndarray:
    arr = _vec(path, value, n)
    if np.any(arr <= 0):
        raise ScenarioError(path, value, "true parameters must be > 0")
    return arr


def _leader_spec(tab: dict, p: int) -> LeaderSpec:
    kind = _require(tab, "leader", "kind")
    q0 = _vec("leader.q0_m", _require(tab, "leader", "q0_m"), p)
    allowed = {
        "constant": {"kind", "q0_m", "velocity_m_s"},
        "sinusoid": {"kind", "q0_m", "amplitude_m_s", "phase_rad", "offset_m_s", "period_s"},
        "waypoints": {"kind", "q0_m", "times_s", "positions_m"},
    }
    if kind not in allowed:
        raise ScenarioError("leader.kind", kind, f"unknown leader motion (known: {', '.join(allowed)})")
    extra = set(tab) - allowed[kind]
    if extra:
        key = sorted(extra)[0]
        raise ScenarioError(f"leader.{key}", tab[key], f"does not apply to leader kind '{kind}'")
    if kind == "constant":
        return LeaderSpec(kind, q0, velocity_m_s=_vec("leader.velocity_m_s", _require(tab, "leader", "velocity_m_s"), p))
    if kind == "sinusoid":
        return LeaderSpec(
            kind,
            q0,
            amplitude_m_s=_vec("leader.amplitude_m_s", _require(tab, "leader", "amplitude_m_s"), p),
            phase_rad=_vec("leader.phase_rad", tab.get("phase_rad", [0.0] * p), p),
            offset_m_s=_vec("leader.offset_m_s", tab.get("offset_m_s", [0.0] * p), p),
            period_s=_num("leader.period_s", _require(tab, "leader", "period_s"), positive=True),
        )
    times = np.asarray(_require(tab, "leader", "times_s"), dtype=float)
    if times.ndim != 1 or times.size < 2 or times[0] != 0.0 or np.any(np.diff(times) <= 0):
        raise ScenarioError("leader.times_s", tab["times_s"], "must start at 0 and increase strictly, at least 2 entries")
    try:
        pos = np.asarray(tab.get("positions_m"), dtype=float)
    except (TypeError, ValueError):
        pos = np.empty(0)
    if pos.shape != (times.size, p) or not np.all(np.isfinite(pos)):
        raise ScenarioError("leader.positions_m", tab.get("positions_m"), f"must be {times.size} points of {p} numbers")
    if not np.array_equal(pos[0], q0):
        raise ScenarioError("leader.positions_m", tab["positions_m"], "the first waypoint must equal leader.q0_m")
    return LeaderSpec(kind, q0, times_s=times, positions_m=pos)


def _check_geometry(followers: list[FollowerSpec], leader: LeaderSpec) -> None:
    pts = np.vstack([leader.q0_m] + [f.q0_m for f in followers])
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] <= 0:
        who = lambda a: "leader" if a == 0 else f"follower {a}"  # noqa: E731
        raise ScenarioError(
            f"followers.{max(i, j)}.q0_m", pts[max(i, j)].tolist(), f"coincides with {who(min(i, j))} (collision at t = 0)"
        )


# ----------------------------------------------------------------------------- files


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package."""
    root = resources.files("zflock.scenarios")
    return sorted(p.name[: -len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


def read_raw(path_or_name: str | Path) -> dict:
    path = Path(path_or_name)
    if path.suffix == ".toml" or path.exists():
        if not path.exists():
            raise ScenarioError("scenario", str(path_or_name), "file not found")
        text = path.read_text()
    else:
        res = resources.files("zflock.scenarios") / f"{path_or_name}.toml"
        if not res.is_file():
            raise ScenarioError(
                "scenario", str(path_or_name), f"no such file or shipped scenario (shipped: {', '.join(scenario_names())})"
            )
        text = res.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("scenario", str(path_or_name), f"not valid TOML: {exc}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``law.gamma=0.05`` → (["law", "gamma"], 0.05).  The value is read as a TOML value,
    and as a bare string when it is not one."""
    if "=" not in text:
        raise ScenarioError("--set", text, "must look like FIELD=VALUE, e.g. law.gamma=0.05")
    key, value_text = text.split("=", 1)
    path = [p for p in key.strip().split(".")]
    if not path or any(not p for p in path):
        raise ScenarioError("--set", text, "FIELD must be a dotted path such as law.gamma or followers.2.theta")
    try:
        value = tomllib.loads(f"x = {value_text.strip()}")["x"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return path, value


def apply_overrides(raw: dict, overrides: Iterable[str]) -> dict:
    raw = copy.deepcopy(raw)
    for text in overrides:
        path, value = parse_override(text)
        if path[0] == "followers":
            if len(path) != 3 or not path[1].isdigit():
                raise ScenarioError("--set", text, "follower fields are set as followers.<id>.<field>")
            fid = int(path[1])
            flist = raw.get("followers", [])
            if not 1 <= fid <= len(flist):
                raise ScenarioError("--set", text, f"no follower {fid} (followers are 1..{len(flist)})")
            flist[fid - 1][path[2]] = value
            continue
        if len(path) != 2:
            raise ScenarioError("--set", text, "FIELD must be <table>.<key>, e.g. law.gamma")
        raw.setdefault(path[0], {})
        if not isinstance(raw[path[0]], dict):
            raise ScenarioError("--set", text, f"'{path[0]}' is not a table")
        raw[path[0]][path[1]] = value
    return raw


def load_scenario(path_or_name: str | Path, overrides: Iterable[str] = ()) -> Scenario:
    """Load a shipped scenario by name, or a TOML file by path, apply ``--set`` style
    overrides, and validate."""
    return scenario_from_dict(apply_overrides(read_raw(path_or_name), overrides))


def write_scenario(sc: Scenario, path: Path) -> None:
    """Write the resolved scenario (overrides applied) as TOML; loading it gives back an
    equal scenario (same ``digest``)."""
    import tomli_w

    Path(path).write_text(tomli_w.dumps(sc.raw))
