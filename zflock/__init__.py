"""zflock: distributed adaptive flocking of Lagrange networks over Zenoh.

    import zflock
    sc = zflock.load("paper-case-2", duration_s=300, overrides={"law.alpha": 0.06})
    result = zflock.run(sc, mode="inproc")      # or "distributed"
    result.summary["final_velocity_error"]; result.arrays["q"]

    zflock.load, zflock.run, zflock.open_run, zflock.sweep   the Python API (docs/api.md;
                                                  zflock/api.py, zflock/sweeps.py)
    zflock.ZflockError   the base of every error zflock raises on purpose: UsageError (a
                  ValueError: input to fix), RunError (a RuntimeError), ProtocolError
                  (zflock/errors.py; docs/api.md, "Errors")
    zflock.store  a run directory's store: open_run, RunReader, the writer (zflock/store/)
    zflock.analysis  metrics, compare, the reference closed loop, figures
    zflock.core   the pure core (models, potentials, graph, scenario, log record)
    zflock.net    the network shell (wire schema, key expressions, transport, role loop)

The API's names load on first use: ``import zflock.core`` stays light (no orchestrator,
Zenoh or Rerun; tests/test_layout.py).
"""
__version__ = "0.1.0"

_API = {
    "load": "zflock.api",
    "run": "zflock.api",
    "open_run": "zflock.api",
    "override_text": "zflock.api",
    "RunResult": "zflock.api",
    "RunInterrupted": "zflock.api",
    "CliError": "zflock.errors",  # the old name of UsageError, the same class
    "ZflockError": "zflock.errors",
    "UsageError": "zflock.errors",
    "RunError": "zflock.errors",
    "ProtocolError": "zflock.errors",
    "ScenarioError": "zflock.core.scenario",
    "Scenario": "zflock.core.scenario",
    "sweep": "zflock.sweeps",
    "SweepResult": "zflock.sweeps",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'zflock' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once loaded, an ordinary attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
