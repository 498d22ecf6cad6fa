"""The compiled kernels of the per-round path — the physics — and which forms they stand in for.

A round's arithmetic is small, and in Python every numpy call or float operation costs
more than the arithmetic it wraps (benchmarks/README.md has the figures), so the hot path
runs typed Cython (``zflock/core/_kernels.pyx``, built by setup.py).  The Python/numpy
forms it replaces stay as the tested oracles and the fallback (tests/test_kernels.py holds
each pair together):

    FollowerKernel, law_step_all   agent/law.py ``PythonLaw``: equal bit for bit
    plant_rk4                      plant/dynamics.py ``_rk4``: equal to a few ulp (numpy's
                                   log1p/expm1 are its own SIMD code on some CPUs)
    neighbour_csr                  graph.adjacency and plant/dynamics.measure's gathers
    plant_step_rk4/_sense          the plant's step and next measurement in one call

Floating point is exact IEEE (no fast-math, no FMA contraction).  The messages' framing is
the network shell's extension (zflock/net/_codec.pyx, zflock/net/codec.py), which reaches
``FollowerKernel`` through _kernels.pxd.

Which form runs: the compiled one when the extension is built from this source, else the
Python one (``STATUS`` says why; ``python -m zflock.core.kernels`` prints it).
``ZFLOCK_KERNELS=python`` selects the Python forms; a run's processes inherit it, so one
run never mixes the two.

The follower's step on flat buffers (n followers, p = dof, pθ parameters, k neighbours;
float64 unless said), ``FollowerKernel(icfg, fcfg).step(k, follower_id, ids, meas, state)
-> (new_state, out)`` as new bytes (``law_step_all`` is the same for every follower at once,
on rows of arrays):

    icfg   int64 [7]              law, sign, model, potential, p, pθ, n   (``law_config``)
    fcfg   [16 + pθ²]             dt, γ, α, tanh k, dead-zone, γ1, γ2, model parameters (4),
                                  potential parameters (5), Γ row-major
    ids    int64 [k]              neighbour ids, ascending (0 = leader)
    meas   [2p + 2kp]             q ‖ q̇ ‖ rel_q (k, p) ‖ rel_q̇ (k, p) — the wire's meas block
    state  [p + pθ + 2(n+1) + 1]  v ‖ θ̂ ‖ α (n+1) ‖ β ‖ initial (n+1; 1.0 = neighbour at round 0)
    out    [4p + pθ + n + 2]      u ‖ v ‖ v̇ ‖ s ‖ θ̂ ‖ α (n+1) ‖ β — the wire's ctrl block
More: docs/design.md, 'Compiled kernels'.
"""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numpy as np

from zflock.core.models import DampedPointMass, DoubleIntegrator, LVLHSpacecraft, TwoLinkArm
from zflock.core.potentials import PaperPotential, SmoothPotential

# codes and buffer slots (the extension holds the same numbers; checked at import)
MODEL_LVLH, MODEL_DOUBLE_INTEGRATOR, MODEL_DAMPED, MODEL_ARM = 1, 2, 3, 4
POTENTIAL_PAPER, POTENTIAL_SMOOTH = 1, 2
LAW_A, LAW_B, LAW_C = 0, 1, 2
SIGN_SGN, SIGN_TANH = 0, 1
ICFG_SIZE = 7
F_DT, F_GAMMA, F_ALPHA, F_TANH, F_DEADZONE, F_GAMMA1, F_GAMMA2, F_MODEL, F_POT, F_GAMMA_MAT = (
    0, 1, 2, 3, 4, 5, 6, 7, 11, 16)
MAX_P = MAX_NPAR = 16
_LAWS = {"A": LAW_A, "B": LAW_B, "C": LAW_C}
_SIGNS = {"sgn": SIGN_SGN, "tanh": SIGN_TANH}

GRID_MIN_AGENTS = 48
"""From this many agents (followers + leader) the neighbour search uses cells of side R
(O(N log N) plus the pairs within 2R); below it checking every pair is cheaper
(benchmarks/compute.py measures both)."""

_SOURCES = (Path(__file__).with_name("_kernels.pyx"), Path(__file__).with_name("_kernels.pxd"))
"""What the extension's build digest covers (setup.py passes the same in)."""


def source_digest(paths) -> str:
    """SHA-256 of the files' bytes one after another: a build's ``SOURCE_SHA256``."""
    h = hashlib.sha256()
    for path in paths:
        h.update(Path(path).read_bytes())
    return h.hexdigest()


def _load():
    if os.environ.get("ZFLOCK_KERNELS", "").lower() == "python":
        return None, "Python forms (ZFLOCK_KERNELS=python)"
    if sys.byteorder != "little":  # the kernels' bytes are the wire's little-endian blocks only here
        return None, "Python forms: the compiled kernels assume a little-endian host"
    try:
        from zflock.core import _kernels
    except ImportError as exc:
        return None, (f"Python forms: the compiled kernels are not built ({exc}); "
                      "build them with `python -m pip install -e .` (needs a C compiler)")
    if all(path.exists() for path in _SOURCES):
        if _kernels.SOURCE_SHA256 != source_digest(_SOURCES):
            return None, ("Python forms: the compiled kernels were built from another version of "
                          f"{' / '.join(path.name for path in _SOURCES)}; rebuild them with "
                          "`python -m pip install -e .`")
    here = {k: v for k, v in globals().items() if k in _kernels.CONSTANTS}
    if here != _kernels.CONSTANTS:
        return None, "Python forms: the compiled kernels' codes differ from zflock/core/kernels.py"
    return _kernels, f"compiled ({Path(_kernels.__file__).name})"


_ext, STATUS = _load()
AVAILABLE = _ext is not None
"""Whether the compiled forms run (``STATUS`` says which and why)."""


def model_form(model) -> tuple[int, np.ndarray] | None:
    """(code, parameters) of the compiled form of ``model``, or None for a model without
    one (its numpy/float forms then run).  Exact types only: a subclass may have
    changed the formulas."""
    t = type(model)
    if t is LVLHSpacecraft:
        return MODEL_LVLH, np.array([model.r0_m, model._n0sq, model._n0, 0.0])
    if t is DoubleIntegrator:
        return MODEL_DOUBLE_INTEGRATOR, np.zeros(4)
    if t is DampedPointMass:
        return MODEL_DAMPED, np.zeros(4)
    if t is TwoLinkArm:
        return MODEL_ARM, np.zeros(4)
    return None


def potential_form(potential) -> tuple[int, np.ndarray] | None:
    t = type(potential)
    if t is PaperPotential:
        return POTENTIAL_PAPER, np.array([potential.d_bar_m, potential.sensing_radius_m, potential.k_far,
                                          potential.k_barrier, potential.wavenumber_rad_per_m])
    if t is SmoothPotential:
        return POTENTIAL_SMOOTH, np.array([potential.d_bar_m, potential.sensing_radius_m, potential.k_far,
                                           potential.k_barrier, 0.0])
    return None


def law_config(params) -> tuple[np.ndarray, np.ndarray] | None:
    """(icfg, fcfg) of one follower's built-in law (``agent.law.AgentParams``), or None
    when some part of it has no compiled form."""
    mf, pf = model_form(params.model), potential_form(params.potential)
    law = params.law
    if mf is None or pf is None or law.kind not in _LAWS or law.sign not in _SIGNS:
        return None
    p, npar = int(params.model.dof), int(params.model.n_params)
    if not (1 <= p <= MAX_P and 1 <= npar <= MAX_NPAR):
        return None
    icfg = np.array([_LAWS[law.kind], _SIGNS[law.sign], mf[0], pf[0], p, npar, params.n_followers], dtype=np.int64)
    fcfg = np.zeros(F_GAMMA_MAT + npar * npar)
    fcfg[:F_MODEL] = [params.dt_s, law.gamma, law.alpha, law.tanh_gain, law.deadzone, params.gamma1, params.gamma2]
    fcfg[F_MODEL:F_POT] = mf[1]
    fcfg[F_POT:F_GAMMA_MAT] = pf[1]
    fcfg[F_GAMMA_MAT:] = np.asarray(params.Gamma, dtype=float).reshape(-1)
    for a in (icfg, fcfg):
        a.flags.writeable = False
    return icfg, fcfg


def state_size(n: int, p: int, n_params: int) -> int:
    """Floats of one follower's state buffer."""
    return p + n_params + 2 * (n + 1) + 1


def output_size(n: int, p: int, n_params: int) -> int:
    """Floats of one follower's output (ctrl) buffer: ``types.output_floats``."""
    return 4 * p + n_params + n + 2


if AVAILABLE:
    FollowerKernel = _ext.FollowerKernel
    law_step_all = _ext.law_step_all
    alpha_sparse = _ext.alpha_sparse
    alpha_dense_checked = _ext.alpha_dense
    plant_rk4 = _ext.plant_rk4
    plant_step_rk4 = _ext.plant_step_rk4
    plant_step_sense = _ext.plant_step_sense

    def neighbour_csr(q: np.ndarray, qd: np.ndarray, q0: np.ndarray, qd0: np.ndarray, R: float):
        """(offsets (n+1,), cols (E,), rel_q (E, p), rel_qd (E, p)) of Ḡ(t_k): follower i's
        neighbours are cols[offsets[i−1]:offsets[i]] (ascending, 0 = leader), edge e = (i, j)
        has rel_q[e] = q_i − q_j and rel_qd[e] = q̇_i − q̇_j.  ||q_i − q_j|| < R, strictly."""
        return _ext.neighbour_csr(q, qd, q0, qd0, float(R), q.shape[0] + 1 >= GRID_MIN_AGENTS)


def main() -> int:  # pragma: no cover - a two-line report
    print(f"zflock kernels: {STATUS}")
    # the report only (never an import of this module): the network shell's half beside it
    from zflock.net import codec

    print(f"zflock wire codec: {codec.STATUS}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
