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


def test_the_api_sweep_and_runner_never_load_the_command_line():
    """The library does not borrow from the command line: ``zflock``, the API, the sweep and
    the runner (and a run, and a refused one) leave ``orchestrator.cli`` unloaded — the
    command line imports the API, never the reverse (zflock/errors.py holds the errors)."""
    code = ("import sys, zflock, orchestrator.api, orchestrator.sweep, orchestrator.runner\n"
            "sc = zflock.load('paper-case-3', duration_s=0.05, overrides={'law.gamma1': 0.01})\n"
            "try:\n    zflock.run(sc, log_every=0)\nexcept Exception:\n    pass\n"
            "with zflock.run(sc) as result:\n    assert result.ok, result.error\n"
            "print(','.join(sorted(m for m in sys.modules if m in ('orchestrator.cli', 'orchestrator.cli_roles'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the library loaded the command line: {out.stdout.strip()}"


def test_the_exit_statuses_are_defined_once():
    """zflock/errors.py holds the exit statuses; the command line and the role processes
    take theirs from it (their names stay, as the same numbers)."""
    import re

    from orchestrator import cli
    from zflock import errors
    from zflock.net import roleproc

    for path in ("orchestrator/cli.py", "zflock/net/roleproc.py"):
        text = (ROOT / path).read_text()
        assert not re.search(r"^EXIT_\w+ *= *\d", text, re.M), f"{path} defines an exit status of its own"
    assert (cli.EXIT_USAGE, cli.EXIT_RUN_FAILED, cli.EXIT_INTERRUPTED, cli.EXIT_INTERNAL) == (
        errors.EXIT_USAGE, errors.EXIT_FAILED, errors.EXIT_SIGINT, errors.EXIT_INTERNAL)
    assert (roleproc.EXIT_OK, roleproc.EXIT_ABORTED, roleproc.EXIT_USAGE, roleproc.EXIT_PEER_LOST,
            roleproc.EXIT_SIGINT, roleproc.EXIT_SIGTERM) == (0, errors.EXIT_FAILED, errors.EXIT_USAGE,
                                                             errors.EXIT_PEER_LOST, 130, 143)
