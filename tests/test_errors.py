"""zflock's errors (zflock/errors.py): every exception class zflock defines is a ZflockError
of the right kind, still the built-in exception it was; the API's messages name Python
parameters, the command line's the flags; one exit status per kind of error."""
import json
import math
import subprocess
import sys

import pytest

import zflock
from conftest import ROOT
from orchestrator import cli
from zflock import errors
from zflock.errors import ProtocolError, RunError, UsageError, ZflockError

PACKAGES = ("zflock", "agent", "plant", "leader", "orchestrator")

KINDS = {
    # input a user can fix: UsageError, and so still a ValueError
    "zflock.core.scenario.ScenarioError": UsageError,
    "zflock.core.potentials.PotentialError": UsageError,
    "zflock.core.pacing.PacingError": UsageError,
    "zflock.core.outages.OutageError": UsageError,
    "zflock.core.lawplugin.LawPluginError": UsageError,
    "zflock.net.keys.KeyExprError": UsageError,
    "zflock.net.roleproc.RoleSetupError": UsageError,
    "orchestrator.run.runner.RunDirError": UsageError,
    # a run that cannot start or go on: RunError, and so still a RuntimeError
    "zflock.net.transport.TransportError": RunError,
    "zflock.net.security.SecurityError": RunError,
    "zflock.store.format.StoreError": RunError,
    "orchestrator.monitor.derive.MonitorError": RunError,
    "orchestrator.run.distributed.network.DistributedError": RunError,
    "orchestrator.run.forkserver.ForkServerError": RunError,
    # a message a process must not act on: ProtocolError, a ValueError
    "agent.law.AgentError": ProtocolError,
    "plant.dynamics.NonFiniteInput": ProtocolError,
}
STOPS = {"zflock.api.RunInterrupted", "zflock.net.roleproc.Stopped", "plant.process.Abort"}
"""Not errors: a stop carried through the stack (a KeyboardInterrupt, a role's stop signal,
the plant's end of a failed run), each caught where it ends (zflock/errors.py)."""
WIRE = {"WireError", "DigestMismatch"}
"""zflock/net/wire.py's, made ProtocolErrors with the wire module's split (its own branch)."""

_WALK = """
import importlib, inspect, json, pkgutil, sys
found = []
for top in {packages!r}:
    pkg = importlib.import_module(top)
    names = [top] + [m.name for m in pkgutil.walk_packages(pkg.__path__, top + ".")]
    for name in names:
        if name.rsplit(".", 1)[-1] == "__main__":
            continue
        mod = importlib.import_module(name)
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if issubclass(cls, BaseException) and cls.__module__ == name:
                found.append(f"{{name}}.{{cls.__qualname__}}")
print(json.dumps(sorted(set(found))))
"""


def _exception_classes() -> list[str]:
    out = subprocess.run([sys.executable, "-c", _WALK.format(packages=PACKAGES)], capture_output=True, text=True,
                         cwd=ROOT, timeout=180)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _load(path: str):
    import importlib

    module, name = path.rsplit(".", 1)
    return getattr(importlib.import_module(module), name)


def test_every_exception_class_is_a_zflock_error_of_its_kind():
    """Walk every module of the packages: each exception class zflock defines is caught as
    ZflockError — and as the built-in it was — unless it is a stop, not an error."""
    found = _exception_classes()
    assert set(KINDS) | STOPS <= set(found), sorted(set(KINDS) | STOPS - set(found))
    stray = []
    for path in found:
        cls = _load(path)
        if path in STOPS:
            assert not issubclass(cls, ZflockError), path
        elif path.rsplit(".", 1)[-1] in WIRE and path.startswith("zflock.net.wire"):
            assert issubclass(cls, ValueError), path  # a ProtocolError once the wire split lands
        elif not issubclass(cls, ZflockError):
            stray.append(path)
    assert not stray, f"not ZflockErrors: {stray}"
    for path, kind in KINDS.items():
        cls = _load(path)
        assert issubclass(cls, kind), (path, kind)
        builtin = RuntimeError if kind is RunError else ValueError
        assert issubclass(cls, builtin), (path, builtin)
    assert zflock.CliError is UsageError and zflock.ScenarioError is _load("zflock.core.scenario.ScenarioError")
    from orchestrator.run import runner
    from zflock import api, sweeps as sweep

    assert cli.CliError is api.CliError is sweep.CliError is UsageError and issubclass(runner.RunDirError, UsageError)


def _refusal(**kwargs) -> ZflockError:
    sc = zflock.load("paper-case-3", duration_s=0.1)
    with pytest.raises(ZflockError) as info:
        zflock.run(sc, **kwargs)
    return info.value


@pytest.mark.slow
def test_the_api_names_its_parameters_not_flags(tmp_path):
    """``zflock.run(sc, log_every=0)`` says ``log_every = 0``, not ``--log-every 0``: the
    parameter the caller gave, with its value as Python writes it."""
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        (dict(log_every=0), UsageError, "log_every", "log_every = 0: need a whole number >= 1"),
        (dict(log_every=2.5), UsageError, "log_every", "log_every = 2.5: need a whole number >= 1"),
        (dict(run_id="bad/id"), UsageError, "run_id", "run_id: run id 'bad/id' is not usable"),
        (dict(rerun="loud"), UsageError, "rerun", "rerun = 'loud': expected save, spawn, serve, off or connect URL"),
        (dict(rerun=["connect"]), UsageError, "rerun", "rerun = ['connect']: needs the viewer's URL too"),
        (dict(pace=math.nan), UsageError, "pace", "pace = nan: must be a finite number > 0"),
        (dict(pace="fast"), UsageError, "pace", "pace = 'fast': expected a number > 0"),
        (dict(focus=9), UsageError, "focus", "focus = 9: the run has followers 1..4"),
        (dict(mode="sideways"), UsageError, "mode", "mode = 'sideways': expected 'inproc' or 'distributed'"),
        (dict(mode="distributed", outages=[]), UsageError, "outages",
         "outages: an outage schedule is replayed by the in-process run (mode='inproc')"),
        (dict(outages=[{"follower": 9, "from_round": 1, "to_round": None}]), UsageError, "outages", "outages: "),
        (dict(start_paused=True), UsageError, "start_paused", "start_paused: nothing could resume the run"),
        (dict(out=afile), UsageError, "out", f"out = {str(afile)!r}: exists and is not a directory"),
    ]
    for kwargs, kind, param, start in cases:
        err = _refusal(**kwargs)
        assert isinstance(err, kind) and err.param == param, (kwargs, type(err), err.param)
        assert str(err).startswith(start), (kwargs, str(err))
        assert "--" not in str(err), (kwargs, str(err))  # no flag: a Python caller typed none
    assert isinstance(_refusal(log_every=0), ValueError)  # a UsageError is a ValueError
    # the run directory: refused by the parameter's name, the cure by the other's
    with zflock.run(zflock.load("paper-case-3", duration_s=0.05), out=tmp_path / "run") as done:
        assert done.ok
    err = _refusal(out=tmp_path / "run")
    assert str(err) == (f"out = {str(tmp_path / 'run')!r}: already holds a run; choose another directory or pass "
                        "overwrite=True to replace it")
    with pytest.raises(UsageError, match=r"^run_dir = .*no such run directory"):
        zflock.open_run(tmp_path / "nowhere")


def test_the_sweep_names_its_parameters(tmp_path):
    cases = [
        (dict(seeds=0), "seeds = 0: need a whole number >= 1"),
        (dict(workers=0), "workers = 0: need a whole number >= 1"),
        (dict(mode="everywhere"), "mode = 'everywhere': expected 'inproc' or 'distributed'"),
        (dict(grid=["law.alpha"]), "grid = 'law.alpha': must look like FIELD=V1,V2,..."),
        (dict(grid={"law.alpha": [0.02]}, overrides={"law.alpha": 0.04}),
         "grid law.alpha: also fixed by 'law.alpha=0.04' (a field is either swept or set)"),
    ]
    for kwargs, start in cases:
        kwargs = {"grid": {"law.alpha": [0.02, 0.04]}, **kwargs}
        with pytest.raises(UsageError) as info:
            zflock.sweep("paper-case-2", out=tmp_path / "sweep", **kwargs)
        assert str(info.value).startswith(start) and "--" not in str(info.value), (kwargs, str(info.value))
    assert not (tmp_path / "sweep").exists()


def _one_line(capsys, argv: list[str], status: int = 2) -> str:
    assert cli.main(argv) == status
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def test_the_command_line_prints_the_same_errors_naming_its_flags(tmp_path, capsys):
    """One function (``cli.user_message``) turns the API's parameters into the flags, so
    the command line's messages stay what they were."""
    afile = tmp_path / "afile"
    afile.write_text("x")
    base = ["run", "paper-case-3", "--inproc", "--quiet", "--duration", "0.1"]
    run = [*base, "--rerun", "off"]
    cases = [
        ([*run, "--log-every", "0"], "zflock: --log-every 0: need a whole number >= 1"),
        ([*run, "--focus", "9"], "zflock: --focus 9: the run has followers 1..4"),
        ([*run, "--run-id", "bad/id"], "zflock: --run-id: run id 'bad/id' is not usable"),
        ([*run, "--pace", "nan"], "zflock: --pace nan: must be a finite number > 0"),
        ([*run, "--out", str(afile)], f"zflock: --out {afile}: exists and is not a directory"),
        ([*base, "--rerun", "loud"], "zflock: --rerun loud: expected save, spawn, serve, off or connect URL"),
        ([*base, "--rerun", "connect"], "zflock: --rerun connect: needs the viewer's URL too"),
        (["run", "paper-case-3", "--quiet", "--outages", "[]"],
         "zflock: --outages: an outage schedule is replayed by the in-process run (--inproc)"),
        ([*run, "--set", "law.gamma1=-1"], "zflock: scenario field 'law.gamma1' = -1"),
        (["sweep", "paper-case-2", "--grid", "law.alpha", "--out", str(tmp_path / "sw")],
         "zflock: --grid law.alpha: must look like FIELD=V1,V2,..."),
        (["sweep", "paper-case-2", "--grid", "law.alpha=0.02", "--seeds", "0", "--out", str(tmp_path / "sw")],
         "zflock: --seeds 0: need a whole number >= 1"),
    ]
    for argv, start in cases:
        line = _one_line(capsys, argv)
        assert line.startswith(start), (argv, line)
    assert not (tmp_path / "sw").exists()


def test_user_message_spells_parameters_as_flags():
    from orchestrator.run.runner import RunDirError

    cases = [
        (UsageError.about("log_every", "need a whole number >= 1", value=0), "--log-every 0: need a whole number >= 1"),
        (UsageError.about("rerun", "no display; use rerun='save' or rerun='serve'", value="spawn"),
         "--rerun spawn: no display; use --rerun save or --rerun serve"),
        (RunDirError.about("out", "already holds a run; choose another directory or pass overwrite=True to replace it",
                           value="/tmp/a b"),
         "--out '/tmp/a b': already holds a run; choose another directory or pass --overwrite to replace it"),
        (RunDirError.about("out", "it does not fit; try a shorter duration_s=S, log_every=M to store every M-th "
                                  "round, rerun='off', disk_check=False to start anyway", value="runs/x"),
         "--out runs/x: it does not fit; try a shorter --duration S, --log-every M to store every M-th round, "
         "--rerun off, --no-disk-check to start anyway"),
        (UsageError.about("start_paused", "nothing could resume the run"),
         "--start-paused: nothing could resume the run"),
        (UsageError("grid network.seed with seeds=3: choose one way", param="grid"),
         "--grid network.seed with --seeds 3: choose one way"),
        (UsageError.about("seeds", "every seed is the same run; use seeds=1", value=3),
         "--seeds 3: every seed is the same run; use --seeds 1"),
        # not about a flag's parameter: as it is (a scenario field, another's words)
        (_load("zflock.core.scenario.ScenarioError")("scenario.duration_s", "out=5", "must be a number"),
         "scenario field 'scenario.duration_s' = 'out=5': must be a number"),
        (UsageError("plain words, pace=2 and all"), "plain words, pace=2 and all"),
        (RunError.about("scheduler", "cannot connect: Timed out\n  trying to connect", value="tcp://h:8786"),
         "--scheduler tcp://h:8786: cannot connect: Timed out trying to connect"),  # one line, always
    ]
    for exc, line in cases:
        assert cli.user_message(exc) == line, (str(exc), cli.user_message(exc))


def test_one_exit_status_per_kind_of_error():
    from zflock.api import RunInterrupted

    class Result:
        error, summary, run_dir = "interrupted", {"rounds": 3}, "runs/x"

    assert errors.exit_status(UsageError("x")) == errors.exit_status(RunError("x")) == errors.EXIT_USAGE == 2
    assert errors.exit_status(KeyboardInterrupt()) == errors.EXIT_SIGINT == 130
    assert errors.exit_status(RunInterrupted(Result(), 15)) == errors.EXIT_SIGTERM == 143
    assert errors.exit_status(ZeroDivisionError()) == errors.EXIT_INTERNAL == 70
