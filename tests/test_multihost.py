"""One secured run over two "hosts": two network namespaces joined by a veth pair, as
README's multi-host recipe.  Host A runs ``zflock run --external agent-3`` with wildcard
tls/ listeners; on host B, follower 3 is started by hand with the certificate bundle the
run wrote for it, and the run equals the in-process run bit for bit.  A follower on host B
with another run's bundle, or none (plain tcp), gets no link, and the run fails naming the
missing follower.

Needs root and ``ip`` (iproute2), as on the development machine and in CI (.ci/run sets
ZFLOCK_REQUIRE_NETNS=1 there, so the test fails instead of skipping); elsewhere it skips
with the reason."""
import os
import subprocess
import sys
import time

import pytest

from conftest import ROOT
from distributed_helpers import StartedByHand, inproc_run
from netns_helpers import two_namespaces
from zflock.analysis.compare import compare_runs
from zflock.core.scenario import load_scenario
from zflock.net.security import RunCredentials

pytestmark = pytest.mark.slow  # every test here runs the distributed system

HOST_A, HOST_B = "10.231.0.1", "10.231.0.2"
P_PORT, O_PORT = 7451, 7450


@pytest.fixture
def two_hosts():
    yield from two_namespaces(HOST_A, HOST_B, "zf")


def _in(ns: str, *cmd: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *cmd]


def _start_host_a(ns: str, run_dir, rid: str, bundles, *extra: str) -> subprocess.Popen:
    cmd = _in(ns, sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--dt", "0.02", "--rerun", "off",
              "--quiet", "--no-figures", "--out", str(run_dir), "--run-id", rid,
              "--listen", f"tls/0.0.0.0:{O_PORT}", "--plant-listen", f"tls/0.0.0.0:{P_PORT}",
              "--external", "agent-3", "--tls-san", HOST_A, "--tls-bundles", str(bundles), *extra)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _agent_3_on_b(ns: str, run_dir, rid: str, tls: list[str], connect_scheme: str = "tls") -> list[str]:
    return _in(ns, sys.executable, "-m", "orchestrator", "agent", "--run", rid, "--scenario",
               str(run_dir / "scenario.toml"), "--id", "3", *tls,
               "--connect", f"{connect_scheme}/{HOST_A}:{P_PORT}", "--connect", f"{connect_scheme}/{HOST_A}:{O_PORT}")


def _finish(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()


def test_a_follower_on_another_host_joins_with_its_bundle(tmp_path, run_ids, two_hosts):
    a, b = two_hosts
    rid = run_ids("netns")
    run_dir, bundles = tmp_path / "run", tmp_path / "bundles"
    host_a = _start_host_a(a, run_dir, rid, bundles, "--duration", "2")
    agent = StartedByHand(_agent_3_on_b(b, run_dir, rid, ["--tls-dir", str(bundles / "agent-3")]),
                          bundles / "agent-3" / "agent-3.key", tmp_path / "agent-3.err", cwd=ROOT)
    try:
        out, err = _finish(host_a, 90)
        assert host_a.returncode == 0, err
        assert agent.wait(timeout=20) == 0
    finally:
        agent.kill()
    assert "stopping after 100 rounds" in (tmp_path / "agent-3.err").read_text()
    assert not (bundles / "agent-3").exists()  # the bundle's key went with the run
    sc = load_scenario(run_dir / "scenario.toml")
    cmp = compare_runs(run_dir, inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0) and cmp.rounds_a == sc.rounds == 100, (cmp.max_abs, cmp.problems)


def test_a_follower_without_a_valid_bundle_cannot_join(tmp_path, run_ids, two_hosts):
    a, b = two_hosts
    rid = run_ids("netns-bad")
    run_dir, bundles = tmp_path / "run", tmp_path / "bundles"
    other = RunCredentials("another-run", [], cert_dir=tmp_path / "other-certs", external=["agent-3"],
                           bundles=tmp_path / "other")
    host_a = _start_host_a(a, run_dir, rid, bundles, "--duration", "2", "--set", "runtime.startup_timeout_s=4")
    ready = bundles / "agent-3" / "agent-3.key"  # the run is up and waiting for agent-3
    rogues = [StartedByHand(_agent_3_on_b(b, run_dir, rid, ["--tls-dir", str(other.bundle_dirs["agent-3"])]),
                            ready, tmp_path / "another-ca.err", cwd=ROOT),
              StartedByHand(_agent_3_on_b(b, run_dir, rid, ["--security", "off"], "tcp"), ready,
                            tmp_path / "plain.err", cwd=ROOT)]
    try:
        t0 = time.monotonic()
        out, err = _finish(host_a, 90)
        # both were started and were still trying to get a link when the run gave up on them
        # (they did not fail for some other reason)
        assert all(r.proc is not None and r.proc.poll() is None for r in rogues), \
            [(tmp_path / f).read_text() for f in ("another-ca.err", "plain.err")]
    finally:
        for r in rogues:
            r.kill()
        other.close()
    assert host_a.returncode == 1, err
    assert "not ready after 4 s" in err and "missing agent-3" in err, err
    assert time.monotonic() - t0 < 60
    events = (run_dir / "logs" / "events.log").read_text()
    assert "[agent-3]" not in events  # never linked: not a line, not a token
