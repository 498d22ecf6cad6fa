"""The plant: true follower dynamics and the range-gated measurements.

True dynamics (EL-dyn) for every follower at once, with the *true* θ_i:

    M_i(q_i) q̈_i + C_i(q_i, q̇_i) q̇_i + g_i(q_i) = u_i

Inputs are held constant over each round (zero-order hold, u_i(t) = u_i(t_k) on
[t_k, t_k + dt]).  The state (q, q̇) of all followers is integrated over the round with the
classical fourth-order Runge–Kutta method in ``plant_substeps`` equal substeps.  With u held,
the right-hand side is smooth, so RK4's error is O(h⁴) per unit time — far below the
controller's first-order sampling error (agent/law.py).

Measurements (all a follower may use, the paper's information constraint): follower i receives its own absolute
q_i, q̇_i and, for each current neighbour j in Ḡ(t_k) (||q_i − q_j|| < R, leader j = 0
included when in range), q_i − q_j and q̇_i − q̇_j.  Nothing else.

Modelled impairments (the scenario's ``[network]`` and ``[plant]`` tables; the models are
in zflock/core/faults.py): ``sense`` is the round's sensing step — ``measure`` itself on
perfect links, else the measurements after loss, delay and noise, with the link states
(delay history, Gilbert–Elliott chains) carried in an explicit ``SensingState`` value;
``plant_step`` integrates the input after saturation.  A follower that no longer answers
(a later fault policy) needs nothing more from these functions: its row of ``u`` is
zero, which never saturates, and every link's draws are keyed by the link, not by who
reads the measurement.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from zflock.core import faults, kernels
from zflock.core.faults import LinkModel, RoundFaults, SensingState, Snapshot
from zflock.core.graph import adjacency, adjacency_numpy
from zflock.core.models import LagrangeModel
from zflock.core.scenario import PlantSpec, Scenario
from zflock.core.types import LeaderState, Measurements, PlantState
from zflock.errors import ProtocolError


@dataclass(frozen=True)
class PlantParams:
    model: LagrangeModel
    theta: np.ndarray  # (n, pθ) true parameters
    dt_s: float
    substeps: int
    sensing_radius_m: float
    links: LinkModel | None = None  # [network] impairments, None for perfect links
    actuator: PlantSpec | None = None  # [plant] with u_max_N set, None for no limit

    @cached_property
    def compiled_form(self) -> tuple[int, np.ndarray] | None:
        """``kernels.model_form`` of the model, made once (None: no compiled RK4)."""
        return kernels.model_form(self.model) if kernels.AVAILABLE else None


def plant_params_from_scenario(sc: Scenario) -> PlantParams:
    theta = np.vstack([f.theta for f in sc.followers])
    theta.setflags(write=False)
    return PlantParams(
        model=sc.model, theta=theta, dt_s=sc.dt_s, substeps=sc.plant_substeps, sensing_radius_m=sc.sensing_radius_m,
        links=LinkModel.of(sc.network, sc.n_followers),
        actuator=sc.plant if sc.plant.u_max_N is not None else None,
    )


def plant_init(sc: Scenario) -> PlantState:
    return PlantState(
        round=0,
        t=0.0,
        q=np.vstack([f.q0_m for f in sc.followers]).astype(float),
        qd=np.vstack([f.qd0_m_s for f in sc.followers]).astype(float),
    )


def measure(state: PlantState, leader: LeaderState, R: float) -> Measurements:
    """The range-gated measurement of every follower at t_k, stacked (``Measurements``;
    element i−1 is follower i's ``Measurement``).

    The compiled kernels find Ḡ(t_k) and gather the relative states over its edges in
    one call (zflock/core/kernels.py ``neighbour_csr``); without them, A comes from
    ``graph.adjacency`` and the relative states are gathered over its edges with numpy
    (one subtraction for every (i, j) pair in range).  Both give the same edges in the
    same order (row-major: each follower's neighbours in ascending id) and the same
    floats (a subtraction is exact either way)."""
    if leader.round != state.round:
        raise ValueError(f"leader state is for round {leader.round}, plant is at round {state.round}")
    if kernels.AVAILABLE:
        q, qd = np.ascontiguousarray(state.q, dtype=float), np.ascontiguousarray(state.qd, dtype=float)
        offsets, cols, rel_q, rel_qd = kernels.neighbour_csr(q, qd, np.ascontiguousarray(leader.q, dtype=float),
                                                             np.ascontiguousarray(leader.qd, dtype=float), R)
        # the kernel's arrays are new, C-contiguous float64 / int64, and so are the copies
        return Measurements.of_fresh(int(state.round), q.copy(), qd.copy(), offsets, cols, rel_q, rel_qd)
    return measure_numpy(state, leader, R)


def measure_numpy(state: PlantState, leader: LeaderState, R: float) -> Measurements:
    """``measure`` without the compiled kernels (their oracle)."""
    A = adjacency_numpy(state.q, leader.q, R)
    q_all = np.vstack([leader.q[None, :], state.q])  # index = agent id
    qd_all = np.vstack([leader.qd[None, :], state.qd])
    rows, cols = np.nonzero(A)  # row-major: each follower's neighbours in ascending id
    rel_q = state.q[rows] - q_all[cols]
    rel_qd = state.qd[rows] - qd_all[cols]
    offsets = np.concatenate([[0], np.cumsum(A.sum(axis=1))])
    return Measurements(state.round, state.q.copy(), state.qd.copy(), offsets, cols, rel_q, rel_qd)


def sensing_init(params: PlantParams) -> SensingState | None:
    """The link state before round 0 (None on perfect links)."""
    return faults.sensing_state_init(params.links)


def sense(state: PlantState, leader: LeaderState, sensing: SensingState | None,
          params: PlantParams) -> tuple[Measurements, SensingState | None, RoundFaults | None]:
    """The round's sensing step: (measurements, the link state for the next round, what
    the round's log record adds — None when nothing is impaired).

    On perfect links this is ``measure`` (the same arrays, bit for bit, at the cost of
    one call).  Otherwise follower i's measurement holds its own q_i, q̇_i (plus noise) and
    the relative states of the links delivered this round: candidates of their
    measurement's round (delayed), not lost, plus noise (zflock/core/faults.py)."""
    links = params.links
    if links is None:
        meas = measure(state, leader, params.sensing_radius_m)
        return meas, None, (None if params.actuator is None else RoundFaults(None, None, params.actuator))
    if leader.round != state.round:
        raise ValueError(f"leader state is for round {leader.round}, plant is at round {state.round}")
    if sensing is None or sensing.round != state.round:
        got = None if sensing is None else sensing.round
        raise ValueError(f"sensing state is for round {got}, plant is at round {state.round}")
    spec = links.spec
    k = state.round
    n = state.q.shape[0]
    p = state.q.shape[1]
    A = adjacency(state.q, leader.q, params.sensing_radius_m)
    x_all = np.concatenate([np.concatenate([leader.q, leader.qd])[None, :],
                            np.concatenate([state.q, state.qd], axis=1)])  # [q | q̇], row = agent id
    now = Snapshot(x_all, A)
    max_age = links.max_age
    history = sensing.history[-max_age:] + (now,) if max_age else ()  # rounds k − max_age .. k

    def past(a: int) -> Snapshot:  # the snapshot of round k − a (round 0 before there is one)
        return history[max(len(history) - 1 - a, 0)]

    age = None  # per delivered link, when delayed
    if k == 0 or max_age == 0:  # round 0 is delivered whole; without delay the measurement is of now
        rows, cols = np.nonzero(A)
        rel = x_all[rows + 1] - x_all[cols]
    elif spec.delay_jitter_rounds == 0:
        a = min(spec.delay_rounds, k)
        then = past(a)
        rows, cols = np.nonzero(then.A)
        rel = then.x_all[rows + 1] - then.x_all[cols]
        age = np.full(rows.size, a, dtype=np.int64)
    else:
        ages = np.minimum(np.arange(spec.delay_rounds, max_age + 1), k)
        snaps = [past(int(a)) for a in ages]
        As = np.stack([s.A for s in snaps])
        rows, cols = np.nonzero(As.any(axis=0))
        pick = (faults.uniforms(links.keys_age[rows, cols], k) * ages.size).astype(np.int64)
        keep = As[pick, rows, cols]
        rows, cols, pick = rows[keep], cols[keep], pick[keep]
        X = np.stack([s.x_all for s in snaps])
        rel = X[pick, rows + 1] - X[pick, cols]
        age = ages[pick]

    dropped = np.zeros((n, n + 1), dtype=bool)
    if links.keys_loss is not None and k > 0:
        u = faults.uniforms(links.keys_loss[rows, cols], k)
        if links.burst is None:
            lost = u < spec.drop_probability
        else:
            lost, sensing = faults.gilbert_elliott_lost(links, sensing, rows, cols, u, k)
        if lost.any():
            dropped[rows[lost], cols[lost]] = True
            keep = ~lost
            rows, cols, rel = rows[keep], cols[keep], rel[keep]
            if age is not None:
                age = age[keep]

    q, qd = state.q.copy(), state.qd.copy()
    rel_q, rel_qd = rel[:, :p], rel[:, p:]
    sq, sv = spec.noise_position_m, spec.noise_velocity_m_s
    if links.keys_noise is not None:  # own state (the diagonal keys) and relative states in one draw
        z_q, z_v = faults.normal_pairs(np.concatenate([links.own_noise_keys, links.keys_noise[rows, cols]]), k, p)
        if sq > 0:
            q += sq * z_q[:n]
            rel_q = rel_q + sq * z_q[n:]
        if sv > 0:
            qd += sv * z_v[:n]
            rel_qd = rel_qd + sv * z_v[n:]

    delivered = np.zeros((n, n + 1), dtype=bool)
    delivered[rows, cols] = True
    counts = np.bincount(rows, minlength=n)
    out = Measurements(k, q, qd, np.concatenate([[0], np.cumsum(counts)]), cols, rel_q, rel_qd)
    delayed = (np.bincount(rows[age > 0], minlength=n) if age is not None else np.zeros(n, dtype=np.int64))
    fields = {"delivered": delivered, "dropped": dropped, "delayed": delayed.astype(np.int64),
              "noisy": np.full(n, links.keys_noise is not None)}
    next_state = SensingState(round=k + 1, history=history, bad=sensing.bad, since=sensing.since)
    return out, next_state, RoundFaults(A, fields, params.actuator)


def _rk4(model: LagrangeModel, q, qd, u, theta, h: float):
    def f(q_, qd_):
        return qd_, model.acceleration(q_, qd_, u, theta)

    k1q, k1v = f(q, qd)
    k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
    k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
    k4q, k4v = f(q + h * k3q, qd + h * k3v)
    return (
        q + (h / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
        qd + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )


class NonFiniteInput(ProtocolError):
    """A follower's commanded input holds a NaN or an infinity: the plant cannot integrate
    it (the distributed plant refuses the same message, zflock/net/wire/)."""


def _check_finite(u: np.ndarray, k: int) -> None:
    if np.isfinite(u.sum()) or np.isfinite(u).all():  # the sum is the fast path; it may overflow
        return
    i, c = (int(x[0]) for x in np.nonzero(~np.isfinite(u)))
    raise NonFiniteInput(f"follower {i + 1}'s input u at round {k} holds a non-finite number "
                         f"({float(u[i, c])!r} at element {c})")


def plant_step(state: PlantState, u: np.ndarray, params: PlantParams) -> PlantState:
    """Integrate every follower over [t_k, t_k + dt] under the held inputs u (n, p): the
    commanded ones, limited first when the scenario sets ``plant.u_max_N``.  A non-finite
    u raises ``NonFiniteInput`` (a law that diverged, e.g. a barrier potential evaluated
    at a noisy distance beyond R), rather than integrating it into a NaN state."""
    h = params.dt_s / params.substeps
    form = params.compiled_form
    if form is not None and params.actuator is None and type(u) is np.ndarray and u.dtype == np.float64 \
            and u.shape == state.q.shape:
        # the usual case in one compiled call: u checked finite, the same RK4 (kernels plant_rk4) into new arrays
        try:
            got = kernels.plant_step_rk4(form[0], form[1], state.q, state.qd, u, params.theta, h, params.substeps)
        except (ValueError, TypeError):  # a state of another dtype or shape: the general path converts or says why
            got = None
        if got is not None:
            return PlantState(round=state.round + 1, t=(state.round + 1) * params.dt_s, q=got[0], qd=got[1])
    u = np.asarray(u, dtype=float)
    if u.shape != state.q.shape:
        raise ValueError(f"controls have shape {u.shape}, expected {state.q.shape}")
    _check_finite(u, state.round)
    if params.actuator is not None:
        u = faults.saturate(u, params.actuator)[0]
    q, qd = state.q, state.qd
    if form is not None:  # the same RK4, compiled (zflock/core/kernels.py plant_rk4)
        q, qd = np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float)
        q_next, qd_next = np.empty_like(q), np.empty_like(qd)
        kernels.plant_rk4(form[0], form[1], q, qd, u, params.theta, h, params.substeps, q_next, qd_next)
        return PlantState(round=state.round + 1, t=(state.round + 1) * params.dt_s, q=q_next, qd=qd_next)
    q, qd = integrate_numpy(params.model, q, qd, u, params.theta, h, params.substeps)
    return PlantState(round=state.round + 1, t=(state.round + 1) * params.dt_s, q=q, qd=qd)


def plant_step_and_measure(state: PlantState, u: np.ndarray, leader_next: LeaderState,
                           params: PlantParams) -> tuple[PlantState, Measurements] | None:
    """``(plant_step(state, u, params), measure(next, leader_next, R))`` — the same
    values, bit for bit — in one compiled call (kernels ``plant_step_sense``), for the
    plant process, which steps round k and senses round k + 1 back to back on its serial
    path; None where that call does not apply (no compiled form, an actuator limit or
    impaired links, u not plain float64 or not finite): the caller then takes
    ``plant_step`` and ``sense``, which also say what is wrong."""
    form = params.compiled_form
    if (form is None or params.actuator is not None or params.links is not None or type(u) is not np.ndarray
            or u.dtype != np.float64 or u.shape != state.q.shape or leader_next.round != state.round + 1):
        return None
    n = state.q.shape[0]
    try:
        got = kernels.plant_step_sense(form[0], form[1], state.q, state.qd, u, params.theta,
                                       params.dt_s / params.substeps, params.substeps, leader_next.q, leader_next.qd,
                                       float(params.sensing_radius_m), n + 1 >= kernels.GRID_MIN_AGENTS)
    except (ValueError, TypeError):  # a state or leader of another dtype or shape: the general path
        return None
    if got is None:
        return None
    q, qd, offsets, cols, rel_q, rel_qd = got
    k = state.round + 1
    nxt = PlantState(round=k, t=k * params.dt_s, q=q, qd=qd)
    return nxt, Measurements.of_fresh(int(k), q.copy(), qd.copy(), offsets, cols, rel_q, rel_qd)


def integrate_numpy(model: LagrangeModel, q, qd, u, theta, h: float, substeps: int):
    """``substeps`` RK4 steps of size h on numpy (the compiled ``plant_rk4``'s oracle, and
    the path of a model without a compiled form)."""
    for _ in range(substeps):
        q, qd = _rk4(model, q, qd, u, theta, h)
    return q, qd
