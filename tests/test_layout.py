"""The tree's split: the pure core and the role step functions import nothing of the
network shell (no zenoh, msgpack or rerun), so the math is testable in one process."""
import os
import subprocess
import sys

import pytest
from conftest import ROOT

PURE = ["zflock.core.types", "zflock.core.models", "zflock.core.potentials", "zflock.core.graph",
        "zflock.core.scenario", "zflock.core.record", "zflock.core.faults", "zflock.core.kernels", "zflock.core.pacing",
        "agent.law",
        "plant.dynamics", "leader.trajectories", "orchestrator.run.inproc"]


def _loaded_after(modules: list[str], bad: str) -> str:
    """In a fresh interpreter: the modules loaded, after importing ``modules``, that the
    expression ``bad`` (over a module's name ``m``) flags, as one comma-separated line."""
    code = ("import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules)
            + f"print(','.join(sorted(m for m in sys.modules if {bad})))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


NO_SHELL = "m.split('.')[0] in ('zenoh', 'msgpack', 'rerun') or m.startswith('zflock.net')"
"""A module of the network shell, or Zenoh, msgpack or Rerun."""


def test_pure_core_imports_no_network_shell():
    loaded = _loaded_after(PURE, NO_SHELL)
    assert loaded == "", f"the pure core pulled in: {loaded}"


def test_importing_zflock_and_its_core_loads_no_orchestrator():
    """``zflock/__init__.py`` re-exports the API (zflock/api.py) lazily: ``import
    zflock.core`` must not pull in the orchestrator, Zenoh, Rerun or Dask."""
    loaded = _loaded_after(["zflock", "zflock.core", "zflock.core.scenario", "zflock.core.lawplugin"],
                           "m.split('.')[0] in ('orchestrator', 'zenoh', 'rerun', 'dask', 'distributed', 'msgpack')")
    assert loaded == "", f"import zflock.core pulled in: {loaded}"


def test_the_api_sweep_and_runner_never_load_the_command_line():
    """The library does not borrow from the command line: ``zflock``, the API, the sweep and
    the runner (and a run, and a refused one) leave ``orchestrator.cli`` unloaded — the
    command line imports the API, never the reverse (zflock/errors.py holds the errors)."""
    code = ("import sys, zflock, zflock.api, zflock.sweeps, orchestrator.run.runner\n"
            "sc = zflock.load('paper-case-3', duration_s=0.05, overrides={'law.gamma1': 0.01})\n"
            "try:\n    zflock.run(sc, log_every=0)\nexcept Exception:\n    pass\n"
            "with zflock.run(sc) as result:\n    assert result.ok, result.error\n"
            "print(','.join(sorted(m for m in sys.modules if m in ('orchestrator.cli', 'orchestrator.cli.roles'))))\n")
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

    for path in ("orchestrator/cli/__init__.py", "zflock/net/roleproc.py"):
        text = (ROOT / path).read_text()
        assert not re.search(r"^EXIT_\w+ *= *\d", text, re.M), f"{path} defines an exit status of its own"
    assert (cli.EXIT_USAGE, cli.EXIT_RUN_FAILED, cli.EXIT_INTERRUPTED, cli.EXIT_INTERNAL) == (
        errors.EXIT_USAGE, errors.EXIT_FAILED, errors.EXIT_SIGINT, errors.EXIT_INTERNAL)
    assert (roleproc.EXIT_OK, roleproc.EXIT_ABORTED, roleproc.EXIT_USAGE, roleproc.EXIT_PEER_LOST,
            roleproc.EXIT_SIGINT, roleproc.EXIT_SIGTERM) == (0, errors.EXIT_FAILED, errors.EXIT_USAGE,
                                                             errors.EXIT_PEER_LOST, 130, 143)


def test_no_module_of_the_core_imports_msgpack_or_the_network_shell():
    """Every module of ``zflock.core`` — its compiled kernels included — loads no msgpack,
    Zenoh, Rerun or ``zflock.net``: the wire's framing, compiled or not, is the network
    shell's (zflock/net/wire/, zflock/net/_codec.pyx)."""
    import pkgutil

    import zflock.core

    mods = sorted(f"zflock.core.{m.name}" for m in pkgutil.iter_modules(zflock.core.__path__))
    assert "zflock.core.kernels" in mods and "zflock.core.record" in mods
    loaded = _loaded_after(mods, NO_SHELL)
    assert loaded == "", f"zflock.core pulled in: {loaded}"


def test_the_core_s_sources_frame_no_message():
    """No source of ``zflock/core`` (.py, .pyx, .pxd) imports msgpack or the network shell
    at its top level, and the core's extension defines none of the wire codec's calls:
    those are zflock/net/_codec.pyx's."""
    import re

    top = re.compile(r"^(import|from|cimport)\s+(msgpack|zenoh|rerun|zflock\.net)\b", re.M)
    sources = [p for p in (ROOT / "zflock" / "core").iterdir() if p.suffix in (".py", ".pyx", ".pxd")]
    assert any(p.suffix == ".pyx" for p in sources)
    for p in sources:
        assert not top.search(p.read_text()), f"{p.name} imports the network shell or msgpack"
    codec_calls = ("encode_meas_all", "parse_meas", "encode_ctrl", "parse_ctrl", "follower_round",
                   "pack_round_record", "decode_records")
    core_src = (ROOT / "zflock" / "core" / "_kernels.pyx").read_text()
    net_src = (ROOT / "zflock" / "net" / "_codec.pyx").read_text()
    for name in codec_calls:
        assert f"def {name}(" not in core_src and f"def {name}(" in net_src, name


def test_both_compiled_extensions_are_in_use_where_required():
    """With ``ZFLOCK_REQUIRE_KERNELS=1`` (CI) the install built both extensions, the core's
    and the network shell's, and both load (tests/test_kernels.py checks the core's alone)."""
    from zflock.core import kernels
    from zflock.net import codec

    if os.environ.get("ZFLOCK_REQUIRE_KERNELS") != "1":
        pytest.skip("ZFLOCK_REQUIRE_KERNELS is not set")
    assert kernels.AVAILABLE, kernels.STATUS
    assert codec.AVAILABLE, codec.STATUS
