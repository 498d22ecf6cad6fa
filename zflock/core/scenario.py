"""Scenarios: a TOML file validated at load time into a frozen ``Scenario``.

Everything that changes a result is a field here: a scenario is data.  A bad field fails
at load with ``ScenarioError`` naming the field path and the value, and an unknown key
fails too, so a typo never silently falls back to a default.

Tables (the shipped ``zflock/scenarios/*.toml`` are complete examples): ``[scenario]``
(name, duration, dt), ``[model]``, ``[graph]`` (R, collision distance), ``[potential]``,
``[law]`` (A, B, C or a plugged-in law), ``[init]`` (the controllers' initial state),
``[leader]``, ``[runtime]`` (timeouts, batches, what a lost follower does), the optional
``[network]`` (modelled link impairments, zflock/core/faults.py; absent = perfect links)
and ``[plant]`` (actuator saturation), and ``[[followers]]`` (initial state, true θ, and
per-follower gains).  Each field's meaning and range: the parsers below and docs/.

Overrides from the command line (``--set law.gamma=0.05``, ``--set followers.2.theta=[40.0]``,
``--duration``, ``--dt``) are applied to the raw table before validation, so an override is
validated exactly like the file.
More: docs/scenarios.md, 'Every field'.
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

from zflock.core.lawplugin import BUILTIN_LAWS, validate_parameters
from zflock.core.models import MODEL_KINDS, LagrangeModel, make_model
from zflock.core.potentials import POTENTIAL_KINDS, PotentialError
from zflock.errors import UsageError


class ScenarioError(UsageError):
    """A scenario field is missing, unknown or out of range.  ``field`` is its dotted path."""

    def __init__(self, field_path: str, value: Any, reason: str):
        self.field = field_path
        self.value = value
        super().__init__(f"scenario field '{field_path}' = {value!r}: {reason}")


# ----------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class LawSpec:
    """Control law A, B or C (agent/law.py) and its common gains, or a plugged-in law
    (zflock/core/lawplugin.py): ``target`` is its class ("module:Name"), ``params`` its
    validated ``Parameters``, and the built-in gains are unused."""

    kind: str  # "A" | "B" | "C" | "package.module:Name" | an entry point's name
    gamma: float  # γ, law A velocity-matching gain
    alpha: float  # α, law B gain
    sign: str  # "sgn" | "tanh"
    tanh_gain: float  # k in tanh(k ·)
    deadzone: float  # law C: no gain growth while the 1-norm on the RHS is below this
    target: str | None = None  # a plugged-in law's class, "module:Name" (None: built-in)
    params: Any = None  # a plugged-in law's Parameters instance

    @property
    def builtin(self) -> bool:
        return self.target is None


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
    # what the plant does with a follower that is lost (its process dead, or silent past
    # round_timeout_s): "abort" ends the run; "drift" integrates it with u = 0 from then on;
    # "restart" as drift, and the orchestrator starts its process again (docs/robustness.md)
    on_follower_loss: str = "abort"
    restart_attempts: int = 3  # restarts per follower and run ("restart")
    restart_backoff_s: float = 0.5  # wait before the first restart; doubled for each further one


@dataclass(frozen=True)
class NetworkSpec:
    """Modelled link impairments of the plant's sensing step (zflock/core/faults.py).
    All zero (the default, and a scenario without ``[network]``): perfect links."""

    seed: int | None = None  # keys every random stream (one per link and purpose)
    drop_probability: float = 0.0  # long-run fraction of relative measurements lost
    burst_mean_rounds: float | None = None  # Gilbert–Elliott: mean length of a loss burst [rounds]
    delay_rounds: int = 0  # a relative measurement is this many rounds old ...
    delay_jitter_rounds: int = 0  # ... plus a uniform 0..jitter more
    noise_position_m: float = 0.0  # σ of the Gaussian noise on q_i and q_i − q_j [m]
    noise_velocity_m_s: float = 0.0  # σ on q̇_i and q̇_i − q̇_j [m/s]

    @property
    def impaired(self) -> bool:
        """Whether any impairment is in effect (else the sensing step is today's, bit for bit)."""
        return (self.drop_probability > 0 or self.delay_rounds > 0 or self.delay_jitter_rounds > 0
                or self.noise_position_m > 0 or self.noise_velocity_m_s > 0)

    @property
    def random(self) -> bool:
        """Whether the sensing step draws from ``seed``'s streams (a loss, a jittered delay,
        noise): only then do runs that differ in ``seed`` alone differ."""
        return (self.drop_probability > 0 or self.delay_jitter_rounds > 0
                or self.noise_position_m > 0 or self.noise_velocity_m_s > 0)


@dataclass(frozen=True)
class PlantSpec:
    """What the plant does to a commanded input before it acts: actuator saturation."""

    u_max_N: float | None = None  # |u| limit in the model's input units (None: no limit)
    u_saturation: str = "axis"  # "axis": clip each component; "norm": scale u to ||u||₂ ≤ u_max


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    dt_s: float
    plant_substeps: int
    model: LagrangeModel
    sensing_radius_m: float
    collision_distance_m: float  # two agents this close or closer have collided (d <= this; 0: only d = 0)
    potential: Any  # PaperPotential | SmoothPotential
    law: LawSpec
    leader: LeaderSpec
    followers: tuple[FollowerSpec, ...]
    runtime: RuntimeSpec
    network: NetworkSpec
    plant: PlantSpec
    raw_json: str = field(repr=False)  # the validated raw table, canonical JSON
    overrides: tuple[str, ...] = field(default=(), repr=False, compare=False)  # the --set texts applied to the file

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
    "runtime": {"round_timeout_s", "startup_timeout_s", "telemetry_batch_rounds", "leader_batch_rounds",
                "on_follower_loss", "restart_attempts", "restart_backoff_s"},
    "network": {"seed", "drop_probability", "burst_mean_rounds", "delay_rounds", "delay_jitter_rounds",
                "noise_position_m", "noise_velocity_m_s"},
    "plant": {"u_max_N", "u_saturation"},
}
_FOLLOWER_KEYS = {"id", "q0_m", "qd0_m_s", "theta", "Gamma", "gamma1", "gamma2", "theta_hat0", "v0_m_s", "alpha0",
                  "beta0"}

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


def _check_law_fields(path: str, tab: dict, kind: str, sign: str | None = None, plugin=None) -> None:
    """Each field of ``tab`` that law ``kind`` never reads fails, naming the law.  A
    plugged-in law (``plugin``, a ``lawplugin.LawPlugin``) reads none of the built-in laws'
    own fields and of the shared ones (``lawplugin.SHARED_FIELDS``) only those it declares in
    ``reads``; its own parameters are checked by ``lawplugin.validate_parameters``."""
    if plugin is not None:
        from zflock.core.lawplugin import SHARED_FIELDS

        own = {f.name for f in plugin.fields} if path == "law" else set()
        for key in sorted(tab):
            if key in own or key == "kind" and path == "law":
                continue
            if key in _LAW_ONLY:
                raise ScenarioError(f"{path}.{key}", tab[key],
                                    f"does not apply to law {kind} (it is {_LAW_ONLY[key][1]})")
            if key in SHARED_FIELDS and key not in plugin.reads:
                raise ScenarioError(f"{path}.{key}", tab[key], f"does not apply to law {kind} (it is "
                                    f"{SHARED_FIELDS[key]}; the law reads "
                                    f"{', '.join(sorted(plugin.reads)) or 'none of them'})")
            if path == "law":
                from zflock.core.lawplugin import parameter_doc

                doc = parameter_doc(plugin)
                known = ", ".join(["kind", *doc, *sorted(plugin.reads & {"Gamma"})])
                raise ScenarioError(f"{path}.{key}", tab[key], f"unknown key of law {kind} (its fields: {known})")
        return
    for key in sorted(tab):
        if key in _LAW_ONLY and kind not in _LAW_ONLY[key][0]:
            raise ScenarioError(f"{path}.{key}", tab[key], f"does not apply to law {kind} (it is {_LAW_ONLY[key][1]})")
    if sign is not None and sign != "tanh" and "tanh_gain" in tab:
        raise ScenarioError(f"{path}.tanh_gain", tab["tanh_gain"],
                            f"applies only with law.sign = 'tanh' (law.sign is {sign!r})")


def _fail(path: str, value: Any, reason: str):
    raise ScenarioError(path, value, reason)


def _plugin_law(kind: Any):
    """The plugged-in law ``law.kind`` names (zflock/core/lawplugin.py)."""
    from zflock.core.lawplugin import LawPluginError, resolve_law

    if not isinstance(kind, str) or not kind:
        raise ScenarioError("law.kind", kind, "must be 'A', 'B', 'C', 'package.module:Name' or a registered law's name")
    try:
        return resolve_law(kind)
    except LawPluginError as exc:
        raise ScenarioError("law.kind", kind, str(exc)) from None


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


FOLLOWER_LOSS_POLICIES = ("abort", "drift", "restart")
"""``runtime.on_follower_loss``: what a lost follower does to the run (docs/robustness.md,
"A lost spacecraft")."""


def _choice(path: str, value: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ScenarioError(path, value, "must be one of " + ", ".join(f'"{c}"' for c in choices))
    return value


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
    """Validate a raw scenario table (as parsed from TOML) into a frozen ``Scenario``.  Each
    table has a parser of its own, called in the file's order (so a table with two bad
    fields is reported by the same first one)."""
    raw = copy.deepcopy(raw)
    unknown = set(raw) - set(_SCHEMA) - {"followers"}
    if unknown:
        key = sorted(unknown)[0]
        raise ScenarioError(key, raw[key], f"unknown table (known: {', '.join(sorted(_SCHEMA) + ['followers'])})")
    top = _scenario_spec(_table(raw, "scenario"))
    model = _model_spec(_table(raw, "model"))
    p, ptheta = model.dof, model.n_params
    R, collision_m = _graph_spec(_table(raw, "graph"))
    potential = _potential_spec(_table(raw, "potential"), R)
    law, plugin, law_defaults = _law_spec(raw)
    defaults = {**law_defaults, **_init_spec(_table(raw, "init", required=False), law.kind, plugin, p, ptheta)}
    leader = _leader_spec(_table(raw, "leader"), p)
    runtime = _runtime_spec(_table(raw, "runtime", required=False))
    followers = _followers_spec(raw.get("followers"), p, ptheta, law.kind, plugin, defaults)
    _check_geometry(followers, leader)
    network = _network_spec(_table(raw, "network", required=False))
    plant = _plant_spec(_table(raw, "plant", required=False))
    return Scenario(
        **top,
        model=model,
        sensing_radius_m=R,
        collision_distance_m=collision_m,
        potential=potential,
        law=law,
        leader=leader,
        followers=tuple(followers),
        runtime=runtime,
        network=network,
        plant=plant,
        raw_json=json.dumps(raw, sort_keys=True, separators=(",", ":")),
    )


def _scenario_spec(top: dict) -> dict:
    """``[scenario]``: the ``Scenario`` fields name, description, duration_s, dt_s, plant_substeps."""
    name = _require(top, "scenario", "name")
    if not isinstance(name, str) or not name:
        raise ScenarioError("scenario.name", name, "must be a non-empty string")
    description = top.get("description", "")
    duration_s = _num("scenario.duration_s", _require(top, "scenario", "duration_s"), positive=True)
    dt_s = _num("scenario.dt_s", _require(top, "scenario", "dt_s"), positive=True)
    if dt_s > duration_s:
        raise ScenarioError("scenario.dt_s", dt_s, f"must not exceed scenario.duration_s = {duration_s}")
    substeps = _int("scenario.plant_substeps", top.get("plant_substeps", 1), minimum=1)
    return {"name": name, "description": str(description), "duration_s": duration_s, "dt_s": dt_s,
            "plant_substeps": substeps}


def _model_spec(mtab: dict) -> LagrangeModel:
    """``[model]``: the kind and only the fields that kind takes."""
    mkind = _require(mtab, "model", "kind")
    if mkind not in MODEL_KINDS:
        raise ScenarioError("model.kind", mkind, f"unknown model (known: {', '.join(sorted(MODEL_KINDS))})")
    accepted = [f.name for f in dataclasses.fields(MODEL_KINDS[mkind]) if f.init]
    for key in sorted(set(mtab) - {"kind"} - set(accepted)):
        raise ScenarioError(f"model.{key}", mtab[key], f"does not apply to model '{mkind}' "
                            f"(its fields: {', '.join(accepted) if accepted else 'none'})")
    try:
        return make_model(mkind, **{k: v for k, v in mtab.items() if k != "kind"})
    except (TypeError, ValueError) as exc:
        raise ScenarioError("model", {k: v for k, v in mtab.items()}, str(exc)) from None


def _graph_spec(gtab: dict) -> tuple[float, float]:
    """``[graph]``: (the sensing radius R, the collision distance, below R)."""
    R = _num("graph.sensing_radius_m", _require(gtab, "graph", "sensing_radius_m"), positive=True)
    collision_m = _num("graph.collision_distance_m", gtab.get("collision_distance_m", 0.0), nonneg=True)
    if collision_m >= R:
        raise ScenarioError("graph.collision_distance_m", collision_m, f"must be below graph.sensing_radius_m = {R}")
    return R, collision_m


def _potential_spec(ptab: dict, R: float):
    """``[potential]``: the kind (default "paper") and its positive parameters, over radius R."""
    pkind = ptab.get("kind", "paper")
    if pkind not in POTENTIAL_KINDS:
        raise ScenarioError("potential.kind", pkind, f"unknown potential (known: {', '.join(POTENTIAL_KINDS)})")
    pargs = {k: _num(f"potential.{k}", v, positive=True) for k, v in ptab.items() if k != "kind"}
    if pkind == "smooth" and "wavenumber_rad_per_m" in pargs:
        raise ScenarioError("potential.wavenumber_rad_per_m", pargs["wavenumber_rad_per_m"],
                            "applies to kind 'paper' only")
    try:
        return POTENTIAL_KINDS[pkind](sensing_radius_m=R, **pargs)
    except PotentialError as exc:
        raise ScenarioError("potential", ptab, str(exc)) from None


def _law_spec(raw: dict) -> tuple[LawSpec, Any, dict]:
    """``[law]``: (the ``LawSpec``, the plugged-in law or None, the followers' defaults
    Gamma, gamma1, gamma2 — unvalidated: each follower's parser validates what it uses).
    A built-in law's table is checked like every table; a plugged-in law's keys are its
    own (``_check_law_fields``, ``lawplugin.validate_parameters``)."""
    lraw = raw.get("law")
    lkind = _require(lraw, "law", "kind") if isinstance(lraw, dict) else None
    plugin = None
    if lkind is None or lkind in BUILTIN_LAWS:
        ltab = _table(raw, "law")
        lkind = _require(ltab, "law", "kind")
    else:
        plugin = _plugin_law(lkind)
        assert isinstance(lraw, dict)  # (lkind was read from it above)
        ltab = lraw
    if plugin is not None:
        _check_law_fields("law", ltab, lkind, plugin=plugin)
        law = LawSpec(kind=lkind, gamma=0.0, alpha=0.0, sign="sgn", tanh_gain=1000.0, deadzone=0.0,
                      target=plugin.target, params=validate_parameters(plugin, ltab, _fail))
        Gamma = _require(ltab, "law", "Gamma") if "Gamma" in plugin.reads else 1.0  # Γ unread: I
        return law, plugin, {"Gamma": Gamma, "gamma1": 0.0, "gamma2": 0.0}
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
    defaults = {"gamma1": ltab.get("gamma1", 0.0), "gamma2": ltab.get("gamma2", 0.0)}
    return law, None, {"Gamma": _require(ltab, "law", "Gamma"), **defaults}


def _init_spec(itab: dict, lkind: str, plugin, p: int, ptheta: int) -> dict:
    """``[init]``: the followers' default controller state v0_m_s, theta_hat0, alpha0,
    beta0 (unvalidated: each follower's parser validates what it uses)."""
    _check_law_fields("init", itab, lkind, plugin=plugin)
    return {
        "v0_m_s": itab.get("v0_m_s", [0.0] * p),
        "theta_hat0": itab.get("theta_hat0", [0.0] * ptheta),
        "alpha0": itab.get("alpha0", 0.0),
        "beta0": itab.get("beta0", 0.0),
    }


def _runtime_spec(rtab: dict) -> RuntimeSpec:
    """``[runtime]``: timeouts, batch sizes and the lost-follower policy, each with its default."""
    runtime = RuntimeSpec(
        round_timeout_s=_num("runtime.round_timeout_s", rtab.get("round_timeout_s", 10.0), positive=True),
        startup_timeout_s=_num("runtime.startup_timeout_s", rtab.get("startup_timeout_s", 60.0), positive=True),
        telemetry_batch_rounds=_int("runtime.telemetry_batch_rounds", rtab.get("telemetry_batch_rounds", 50),
                                    minimum=1),
        leader_batch_rounds=_int("runtime.leader_batch_rounds", rtab.get("leader_batch_rounds", 64), minimum=1),
        on_follower_loss=_choice("runtime.on_follower_loss", rtab.get("on_follower_loss", "abort"),
                                 FOLLOWER_LOSS_POLICIES),
        restart_attempts=_int("runtime.restart_attempts", rtab.get("restart_attempts", 3), minimum=0),
        restart_backoff_s=_num("runtime.restart_backoff_s", rtab.get("restart_backoff_s", 0.5), nonneg=True),
    )
    if runtime.leader_batch_rounds > MAX_LEADER_BATCH:
        raise ScenarioError("runtime.leader_batch_rounds", runtime.leader_batch_rounds,
                            f"must be <= {MAX_LEADER_BATCH} (one leader/state message must stay below Zenoh's frame)")
    return runtime


def _followers_spec(flist: Any, p: int, ptheta: int, lkind: str, plugin, defaults: dict) -> list[FollowerSpec]:
    """``[[followers]]``: a non-empty array, numbered 1..n in order (``_follower_spec`` each)."""
    if not isinstance(flist, list) or not flist:
        raise ScenarioError("followers", flist, "must be a non-empty array of tables [[followers]]")
    return [_follower_spec(idx, ftab, p, ptheta, lkind, plugin, defaults) for idx, ftab in enumerate(flist)]


def _follower_spec(idx: int, ftab: Any, p: int, ptheta: int, lkind: str, plugin, defaults: dict) -> FollowerSpec:
    """The follower at ``idx``: its own fields, and the law's and ``[init]``'s ``defaults``
    for those it does not set (an error in a default names the table it came from)."""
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
    _check_law_fields(path, ftab, lkind, plugin=plugin)

    def own(key: str, table: str) -> str:  # the field path of a value: the follower's own, or the default's
        return f"{path}.{key}" if key in ftab else f"{table}.{key}"

    return FollowerSpec(
        id=fid,
        q0_m=_vec(f"{path}.q0_m", _require(ftab, path, "q0_m"), p),
        qd0_m_s=_vec(f"{path}.qd0_m_s", ftab.get("qd0_m_s", [0.0] * p), p),
        theta=_positive_params(f"{path}.theta", _require(ftab, path, "theta"), ptheta),
        theta_hat0=_vec(f"{path}.theta_hat0", ftab.get("theta_hat0", defaults["theta_hat0"]), ptheta),
        v0_m_s=_vec(f"{path}.v0_m_s", ftab.get("v0_m_s", defaults["v0_m_s"]), p),
        Gamma=_gain_matrix(own("Gamma", "law"), ftab.get("Gamma", defaults["Gamma"]), ptheta),
        gamma1=_num(own("gamma1", "law"), ftab.get("gamma1", defaults["gamma1"]), nonneg=True),
        gamma2=_num(own("gamma2", "law"), ftab.get("gamma2", defaults["gamma2"]), nonneg=True),
        alpha0=_num(own("alpha0", "init"), ftab.get("alpha0", defaults["alpha0"]), nonneg=True),
        beta0=_num(own("beta0", "init"), ftab.get("beta0", defaults["beta0"]), nonneg=True),
    )


MAX_DELAY_ROUNDS = 10_000
"""Largest ``network.delay_rounds + network.delay_jitter_rounds``: the plant keeps that
many rounds of true states (at N = 256, p = 3, about 12 KB a round)."""

_RANDOM_NETWORK_KEYS = ("drop_probability", "delay_jitter_rounds", "noise_position_m", "noise_velocity_m_s")


def _network_spec(tab: dict) -> NetworkSpec:
    """``[network]``: every key optional; one that cannot act under the others is an error."""
    random_keys = [f"network.{key}" for key in _RANDOM_NETWORK_KEYS if key in tab]
    seed = None
    if "seed" in tab:
        if not random_keys:
            raise ScenarioError("network.seed", tab["seed"], "applies only with network.drop_probability, "
                                "network.delay_jitter_rounds or a network.noise_* field (nothing here is random)")
        seed = _int("network.seed", tab["seed"], minimum=0)
    elif random_keys:
        raise ScenarioError("network.seed", None, f"is required with {random_keys[0]} (it keys the random streams)")
    p = _num("network.drop_probability", tab.get("drop_probability", 0.0), nonneg=True)
    if p > 1:
        raise ScenarioError("network.drop_probability", tab["drop_probability"], "must be a probability in 0..1")
    burst = None
    if "burst_mean_rounds" in tab:
        value = tab["burst_mean_rounds"]
        if "drop_probability" not in tab:
            raise ScenarioError("network.burst_mean_rounds", value, "applies only with network.drop_probability")
        burst = _num("network.burst_mean_rounds", value, positive=True)
        if burst < 1:
            raise ScenarioError("network.burst_mean_rounds", value, "must be >= 1 (a burst lasts at least one round)")
        if p >= 1:
            raise ScenarioError("network.burst_mean_rounds", value,
                                "does not apply with network.drop_probability = 1 (every measurement is lost)")
        if burst < p / (1 - p):
            raise ScenarioError("network.burst_mean_rounds", value,
                                f"must be >= p/(1-p) = {p / (1 - p):.6g} for network.drop_probability = {p:g} "
                                "(shorter bursts cannot add up to that loss rate)")
    delay = _int("network.delay_rounds", tab.get("delay_rounds", 0), minimum=0)
    jitter = _int("network.delay_jitter_rounds", tab.get("delay_jitter_rounds", 0), minimum=0)
    if delay + jitter > MAX_DELAY_ROUNDS:
        field_path = "network.delay_jitter_rounds" if "delay_jitter_rounds" in tab else "network.delay_rounds"
        raise ScenarioError(field_path, tab[field_path.split(".")[1]],
                            f"delay_rounds + delay_jitter_rounds must be <= {MAX_DELAY_ROUNDS}")
    return NetworkSpec(
        seed=seed, drop_probability=p, burst_mean_rounds=burst, delay_rounds=delay, delay_jitter_rounds=jitter,
        noise_position_m=_num("network.noise_position_m", tab.get("noise_position_m", 0.0), nonneg=True),
        noise_velocity_m_s=_num("network.noise_velocity_m_s", tab.get("noise_velocity_m_s", 0.0), nonneg=True),
    )


def _plant_spec(tab: dict) -> PlantSpec:
    """``[plant]``: actuator saturation (``u_saturation`` only with ``u_max_N``)."""
    if "u_max_N" not in tab:
        if "u_saturation" in tab:
            raise ScenarioError("plant.u_saturation", tab["u_saturation"], "applies only with plant.u_max_N")
        return PlantSpec()
    mode = tab.get("u_saturation", "axis")
    if mode not in ("axis", "norm"):
        raise ScenarioError("plant.u_saturation", mode, "must be 'axis' (clip each component) or 'norm' (scale u)")
    return PlantSpec(u_max_N=_num("plant.u_max_N", tab["u_max_N"], positive=True), u_saturation=mode)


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
        return LeaderSpec(kind, q0,
                          velocity_m_s=_vec("leader.velocity_m_s", _require(tab, "leader", "velocity_m_s"), p))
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
        raise ScenarioError("leader.times_s", tab["times_s"],
                            "must start at 0 and increase strictly, at least 2 entries")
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
            f"followers.{max(i, j)}.q0_m", pts[max(i, j)].tolist(),
            f"coincides with {who(min(i, j))} (collision at t = 0)"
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
        if not path.is_file():
            raise ScenarioError("scenario", str(path_or_name), "is not a file (a shipped scenario name or a TOML file)")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError("scenario", str(path_or_name), f"cannot be read: {exc}") from None
    else:
        res = resources.files("zflock.scenarios") / f"{path_or_name}.toml"
        if not res.is_file():
            raise ScenarioError(
                "scenario", str(path_or_name),
                f"no such file or shipped scenario (shipped: {', '.join(scenario_names())})"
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
    overrides, and validate.  ``sc.overrides`` records the override texts (provenance:
    the resolved table, and so ``digest``, already holds their values)."""
    overrides = tuple(overrides)
    sc = scenario_from_dict(apply_overrides(read_raw(path_or_name), overrides))
    return dataclasses.replace(sc, overrides=overrides) if overrides else sc


def write_scenario(sc: Scenario, path: Path) -> None:
    """Write the resolved scenario (overrides applied) as TOML; loading it gives back an
    equal scenario (same ``digest``)."""
    import tomli_w

    Path(path).write_text(tomli_w.dumps(sc.raw))
