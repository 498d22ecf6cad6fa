"""The tree's split: the pure core and the role step functions import nothing of the
network shell (no zenoh, msgpack or rerun), so the math is testable in one process."""
import subprocess
import sys

from conftest import ROOT

PURE = ["zflock.core.types", "zflock.core.models", "zflock.core.potentials", "zflock.core.graph",
        "zflock.core.scenario", "zflock.core.record", "zflock.core.faults", "zflock.core.kernels", "zflock.core.pacing",
        "agent.law",
        "plant.dynamics", "leader.trajectories", "orchestrator.inproc"]


def test_pure_core_imports_no_network_shell():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in PURE)
            + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'msgpack', 'rerun')"
              " or m.startswith('zflock.net'))\nprint(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the pure core pulled in: {out.stdout.strip()}"


def test_importing_zflock_and_its_core_loads_no_orchestrator():
    """``zflock/__init__.py`` re-exports the API (orchestrator/api.py) lazily: ``import
    zflock.core`` must not pull in the orchestrator, Zenoh, Rerun or Dask."""
    code = ("import sys, zflock, zflock.core, zflock.core.scenario, zflock.core.lawplugin\n"
            "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('orchestrator', 'zenoh', 'rerun', 'dask', 'distributed', 'msgpack'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"import zflock.core pulled in: {out.stdout.strip()}"
