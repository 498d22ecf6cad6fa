"""The fork server (orchestrator/run/forkserver.py): children are real processes in their own
sessions, their exit statuses come back as subprocess.Popen's would, and nothing outlives
the server."""
import os
import signal
import sys
import time

import psutil
import pytest
import zenoh

from orchestrator.run.forkserver import ForkServer, ForkServerError
from zflock.net.transport import ZenohOptions, child_env, free_port, loopback, session_config


@pytest.fixture
def server(tmp_path):
    s = ForkServer("fs-test-run", child_env(ZenohOptions()), sys.executable, tmp_path / "forkserver.err")
    yield s
    s.close()


def test_children_are_own_sessions_and_report_exit_statuses(server, tmp_path):
    # a usage error: the agent's own one-line message in its err file, status 2
    bad = server.spawn("agent-1", "agent.process", ["--run", "fs-test-run", "--scenario", str(tmp_path / "none.toml"),
                                                    "--id", "1"], tmp_path / "a.out", tmp_path / "a.err")
    assert bad.wait(timeout=20) == 2
    assert "python -m agent" in (tmp_path / "a.err").read_text()
    # a child that waits (a floor echo with nobody to talk to), then is killed
    echo = server.spawn("echo", "orchestrator.bench.floor", ["--run", "fs-test-run", "echo", "--id", "1",
                                                       "--connect", "tcp/127.0.0.1:9", "--security", "off"], None, None)
    p = psutil.Process(echo.pid)
    assert p.ppid() == server.proc.pid and os.getpgid(echo.pid) == echo.pid  # its own session
    assert echo.poll() is None or echo.poll() == 2  # (a dead endpoint may already have ended it)
    if echo.poll() is None:
        os.killpg(echo.pid, signal.SIGKILL)
        assert echo.wait(timeout=10) == -signal.SIGKILL


def test_unknown_module_is_refused(server, tmp_path):
    with pytest.raises(ForkServerError, match="unknown module 'os'"):
        server.spawn("x", "os", [], None, None)


_FAILING_FORK = """
import errno, os
_real, _count = os.fork, [0]
def _fork():
    _count[0] += 1
    if _count[0] % 2 == 0:  # every second fork: as at a process limit (RLIMIT_NPROC)
        raise OSError(errno.EAGAIN, os.strerror(errno.EAGAIN))
    return _real()
os.fork = _fork
"""


def test_a_fork_that_fails_is_that_childs_error_and_the_server_goes_on(tmp_path):
    """A failed fork (EAGAIN at a process limit) is the error of that request alone: the
    children before and after it start, report their exits, and the server serves later
    requests (it used to die, taking the run's every process with it)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_FAILING_FORK)
    env = {**child_env(ZenohOptions()), "PYTHONPATH": os.pathsep.join([str(site), *sys.path])}
    s = ForkServer("fs-test-fork", env, sys.executable, tmp_path / "forkserver.err")
    try:
        bad_flags = ["--run", "fs-test-fork", "--scenario", str(tmp_path / "none.toml"), "--id", "1"]
        got = s.spawn_many([(f"agent-{i}", "agent.process", bad_flags, None, tmp_path / f"a{i}.err")
                            for i in range(1, 5)])
        failed = sorted(name for name, p in got.items() if isinstance(p, ForkServerError))
        assert failed == ["agent-2", "agent-4"], got
        assert "fork failed" in str(got["agent-2"]) and "Resource temporarily unavailable" in str(got["agent-2"])
        assert [got[name].wait(timeout=20) for name in ("agent-1", "agent-3")] == [2, 2]  # started, ran, ended
        later = s.spawn_many([("agent-5", "agent.process", bad_flags, None, None),
                              ("agent-6", "agent.process", bad_flags, None, None)])
        assert isinstance(later["agent-6"], ForkServerError) and later["agent-5"].wait(timeout=20) == 2
        assert s.proc.poll() is None  # the server is still there
    finally:
        s.close()


def test_closing_the_server_kills_what_is_left(tmp_path):
    s = ForkServer("fs-test-run-2", child_env(ZenohOptions()), sys.executable, tmp_path / "forkserver.err")
    # a plant waiting for processes that never come (startup timeout far away)
    sc = tmp_path / "sc.toml"
    from zflock.core.scenario import load_scenario, write_scenario

    write_scenario(load_scenario("paper-case-3", ["runtime.startup_timeout_s=600"]), sc)
    plant = s.spawn("plant", "plant.process", ["--run", "fs-test-run-2", "--scenario", str(sc), "--listen",
                                                "tcp/127.0.0.1:0", "--no-collector", "--security", "off"],
                    tmp_path / "p.out", tmp_path / "p.err")
    time.sleep(0.5)
    assert psutil.pid_exists(plant.pid) and plant.poll() is None
    s.close()
    deadline = time.monotonic() + 5
    while psutil.pid_exists(plant.pid) and psutil.Process(plant.pid).status() != psutil.STATUS_ZOMBIE:
        assert time.monotonic() < deadline, "the plant outlived its fork server"
        time.sleep(0.05)


def test_the_fork_servers_preloaded_scenario_serves_only_the_same_file_bytes(tmp_path):
    """The fork server loads a run's scenario once before forking its roles
    (roleproc.preload_role_inputs); a role takes it only while the file's bytes and the
    overrides are the ones it was loaded from, and it equals a fresh load."""
    from agent.process import build_parser
    from orchestrator.bench import scaled_scenario
    from zflock.core.scenario import load_scenario, write_scenario
    from zflock.net import roleproc

    path = tmp_path / "s.toml"
    write_scenario(scaled_scenario(4, 10), path)
    roleproc._PRELOADED.clear()
    try:
        roleproc.preload_role_inputs(build_parser, ["--run", "r-1", "--scenario", str(path), "--id", "2",
                                                    "--connect", "tcp/127.0.0.1:7447"])
        (sc,) = roleproc._PRELOADED.values()
        assert roleproc._load_scenario(str(path), None) is sc
        assert sc.digest == load_scenario(str(path)).digest
        assert roleproc._load_scenario(str(path), ["scenario.dt_s=0.02"]) is not sc  # other overrides
        path.write_text(path.read_text().replace("dt_s = 0.01", "dt_s = 0.005"))
        fresh = roleproc._load_scenario(str(path), None)
        assert fresh is not sc and fresh.dt_s == 0.005
        roleproc.preload_role_inputs(build_parser, ["--run", "r-1", "--scenario", str(tmp_path / "missing.toml")])
        assert len(roleproc._PRELOADED) == 1  # a path that is not there: left to the child to report
    finally:
        roleproc._PRELOADED.clear()


def _held_batch(server, reqs):
    """``spawn_many(reqs, together=True)`` with the release line held back: (processes, release())."""
    lines = []
    real_write = server.proc.stdin.write

    def split_write(data):  # hold back the release line: the batch must wait for it
        head, _, tail = data.rpartition(b'{"release": true}\n')
        lines.append(b'{"release": true}\n')
        return real_write(head + tail)

    server.proc.stdin.write = split_write
    try:
        got = server.spawn_many(reqs, together=True)
    finally:
        server.proc.stdin.write = real_write

    def release():
        server.proc.stdin.write(lines[0])
        server.proc.stdin.flush()

    return got, release


@pytest.mark.slow
def test_a_held_batch_opens_no_session_before_every_child_of_it_is_forked(server, tmp_path):
    """``spawn_many(..., together=True)``: every child leads its own session and has its pid
    reported at once, and runs its role up to its first Zenoh session (its flags, scenario
    and session config, while the server forks the rest), but opens no session before the
    whole batch is forked and released: the listener they dial sees none of them until then."""
    port = free_port()
    listener = zenoh.open(session_config(ZenohOptions(listen=(loopback(port),))))
    try:
        reqs = [(f"agent-{i}", "agent.process", ["--run", "fs-test-run", "--scenario", "swarm-16", "--id", str(i),
                                                "--security", "off", "--connect", loopback(port)],
                 None, tmp_path / f"a{i}.err") for i in (1, 2, 3)]
        got, release = _held_batch(server, reqs)
        assert set(got) == {"agent-1", "agent-2", "agent-3"}
        for p in got.values():
            assert os.getpgid(p.pid) == p.pid and p.poll() is None
        time.sleep(1.0)
        assert all(p.poll() is None for p in got.values())  # held, not failed
        assert list(listener.info.peers_zid()) == []  # and not one of them has dialled
        assert all((tmp_path / f"a{i}.err").exists() for i in (1, 2, 3))  # (their role has started)
        release()
        deadline = time.monotonic() + 20
        while len(list(listener.info.peers_zid())) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(list(listener.info.peers_zid())) == 3  # released: each opened its session
        assert all(p.poll() is None for p in got.values())
    finally:
        listener.close()


def test_a_held_child_that_cannot_start_ends_before_the_release(server, tmp_path):
    """A held child whose flags or scenario are wrong says so and exits at once (its exit
    is reported while the batch is still held); one released later runs as usual."""
    reqs = [(f"agent-{i}", "agent.process", ["--run", "fs-test-run", "--scenario", str(tmp_path / "none.toml"),
                                            "--id", str(i)], None, tmp_path / f"a{i}.err") for i in (1, 2, 3)]
    got, release = _held_batch(server, reqs)
    assert [p.wait(timeout=20) for p in got.values()] == [2, 2, 2]  # before any release
    assert "python -m agent" in (tmp_path / "a1.err").read_text()
    release()
