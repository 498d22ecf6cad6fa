"""Failures of the distributed runtime: a follower killed or frozen mid-run, SIGINT/SIGTERM
on the orchestrator, and malformed, stale, duplicated and mis-addressed messages injected
into a live run.  Each ends cleanly: a message naming the process and the round, the logs
up to that round in the run directory, a non-zero status, and no process left."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from conftest import make_scenario
from distributed_helpers import StartedByHand, distributed_run, inproc_run, processes_of
from zflock.analysis.compare import compare_runs
from zflock.store import open_run, read_records
from zflock.net import wire
from zflock.net.keys import RunKeys
from zflock.net.transport import ZenohOptions, free_port, loopback, open_session

from conftest import ROOT

pytestmark = pytest.mark.slow  # every test here runs the distributed system


def start_cli_run(run_dir: Path, run_id: str, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--duration", "200", "--rerun", "off",
           "--quiet", "--no-figures", "--out", str(run_dir), "--run-id", run_id, *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def wait_for_rounds(run_dir: Path, proc: subprocess.Popen, rounds: int, timeout_s: float = 60.0) -> None:
    """Poll the run's log until it holds ``rounds`` records (the test's own clock)."""
    deadline = time.monotonic() + timeout_s
    store = run_dir / "store.zarr" / ".zmetadata"
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if store.exists() and open_run(run_dir).rounds >= rounds:
            return
        time.sleep(0.05)
    raise AssertionError(f"the run did not log {rounds} rounds in {timeout_s} s")


def pid_of(run_dir: Path, name: str) -> int:
    """The pid of process ``name`` of the run, from the run's logs/processes.json."""
    return int(json.loads((run_dir / "logs" / "processes.json").read_text())[name]["pid"])


def test_killed_follower_fails_the_run_naming_it_and_the_round(tmp_path, run_ids):
    rid, run_dir = run_ids("kill"), tmp_path / "run"
    proc = start_cli_run(run_dir, rid)
    try:
        wait_for_rounds(run_dir, proc, 20)
        os.kill(pid_of(run_dir, "agent-2"), signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, err
    line = [ln for ln in err.splitlines() if "run failed" in ln][0]
    assert "agent-2 exited" in line and "during round" in line
    k = int(line.split("during round ")[1].split()[0])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and "agent-2" in summary["error"]
    recs = read_records(run_dir)
    assert len(recs) == summary["rounds"] == k and [r["k"] for r in recs] == list(range(k))  # every round before k
    report = json.loads((run_dir / "logs" / "distributed.json").read_text())
    assert report["failed_process"] == "agent-2" and report["exit_codes"]["agent-2"] == -signal.SIGKILL
    assert "[plant] error: agent-2 exited" in (run_dir / "logs" / "events.log").read_text()
    # the abort names every batch it sent, the one flushed on the way out too (the
    # orchestrator drains that many: counted before that flush, the last rounds could be lost)
    batches = report["integrity"]["telemetry_batches"]
    assert batches["claimed"] == batches["received"] > 0, batches


def test_frozen_follower_times_out_after_the_round_bound(tmp_path, run_ids):
    sc = make_scenario("paper-case-1", ["scenario.duration_s=200", "scenario.dt_s=0.02", "runtime.round_timeout_s=0.5"])
    frozen = {}

    def freeze_agent_3(run, rounds_logged):
        if rounds_logged >= 10 and not frozen:
            frozen["pid"] = run.children["agent-3"].pid
            frozen["t"] = time.monotonic()
            os.kill(frozen["pid"], signal.SIGSTOP)

    res = distributed_run(sc, tmp_path / "run", run_ids("freeze"), on_round=freeze_agent_3)
    assert frozen and res.failed_process == "agent-3"
    assert "agent-3 did not answer round" in res.error and "within 0.5 s" in res.error, res.error
    k = int(res.error.split("round ")[1].split()[0])
    assert res.rounds == k and len(read_records(tmp_path / "run")) == k
    assert res.exit_codes["agent-3"] == -signal.SIGKILL  # a frozen process is killed, not waited for


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_on_the_orchestrator_stops_everything_cleanly(tmp_path, run_ids, sig):
    rid, run_dir = run_ids("sig"), tmp_path / "run"
    proc = start_cli_run(run_dir, rid)
    try:
        wait_for_rounds(run_dir, proc, 10)
        children = processes_of(rid)
        assert len(children) >= 7  # orchestrator, plant, leader, 4 followers
        os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + sig, err  # the shell's convention: 130 for Ctrl-C, 143 for SIGTERM
    assert f"interrupted by {sig.name} during round" in err, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["rounds"] >= 10
    assert len(read_records(run_dir)) == summary["rounds"]
    report = json.loads((run_dir / "logs" / "distributed.json").read_text())
    assert all(code == 1 for code in report["exit_codes"].values()), report["exit_codes"]


class Injector:
    """A Zenoh peer every process of the run is linked to, sending bad messages."""

    def __init__(self, run_id: str, port: int, dims: wire.Dims):
        self.keys = RunKeys(run_id)
        self.run_id = run_id
        self.dims = dims
        self.session = open_session(ZenohOptions(listen=(loopback(port),)))  # plain tcp: an insider's tap
        self.captured: dict[str, list[bytes]] = {}
        self.sent = 0
        self._lock = threading.Lock()
        self.subs = [self.session.declare_subscriber(k, self._capture, allowed_origin=zenoh.Locality.REMOTE) for k in
                     (f"{self.keys.prefix}/meas/1", f"{self.keys.prefix}/ctrl/2", self.keys.leader_req)]

    def _capture(self, sample):
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        msg = msgpack.unpackb(data, raw=False)  # only the run's own processes' messages arrive here
        if msg.get("type") == "event" or msg.get("k", 0) < 2 or msg.get("k", 0) > 30:
            return
        with self._lock:
            hist = self.captured.setdefault(key, [])
            hist.append(data)
            self._attack(key, data, hist)

    def put(self, key, payload):
        self.session.put(key, payload)
        self.sent += 1

    def _attack(self, key: str, data: bytes, hist: list[bytes]) -> None:
        msg = msgpack.unpackb(data, raw=False)
        tampered = lambda **ch: msgpack.packb({**msg, **ch}, use_bin_type=True)  # noqa: E731
        # first the copies whose reason shows only while their round is still checked (the
        # receivers check the round before the sender, the key and the fields): put at once,
        # before the ones below that are rejected whenever they come
        if key.endswith("/ctrl/2"):
            self.put(self.keys.ctrl(3), data)  # mis-addressed: agent-2's answer on agent-3's key
            self.put(self.keys.ctrl(9), data)  # a follower that does not exist
            self.put(key, tampered(**{"from": "plant"}))  # wrong sender
            nan_u = bytearray(msg["f"])
            nan_u[8:16] = np.float64(np.nan).tobytes()  # u[1] = NaN
            self.put(key, tampered(f=bytes(nan_u)))  # non-finite
            self.put(key, tampered(dims=[3, 1, 2], f=msg["f"][:-16]))  # wrong shape (alpha of 3)
        elif key.endswith("/meas/1"):
            self.put(self.keys.meas(2), data)  # mis-addressed: follower 1's measurement to follower 2
            self.put(key, tampered(**{"from": "agent-1"}))  # wrong sender
            self.put(key, tampered(ids=[0, 1]))  # follower 1 listed as its own neighbour
        else:  # leader/req
            self.put(self.keys.leader_state, tampered(type="leader_state", **{"from": "plant"}))
        self.put(key, data)  # duplicated (or, if it overtakes the original, the original is)
        if len(hist) > 1:
            self.put(key, hist[-2])  # last round's message again: a replay (the receiver still checks that round)
        if len(hist) > 3:
            self.put(key, hist[-4])  # stale: a round before the ones the receiver still checks
        self.put(key, os.urandom(40))  # malformed
        self.put(key, b"")  # empty
        self.put(key, tampered(v=99))  # another schema version
        self.put(key, tampered(run="someone-else"))  # another run
        self.put(key, tampered(k=msg["k"] + 1000))  # early (a near future round would be valid later)
        if msg["k"] == 5:
            # a stop on the orchestrator's key from someone else, and a forged end on another's key
            self.put(self.keys.event("orchestrator"), wire.encode_event("stop", "not yours to stop", run=self.run_id,
                                                                        sender="agent-2", level="error"))
            self.put(self.keys.event("agent-2"), wire.encode_event("finished", "forged end", run=self.run_id,
                                                                   sender="plant"))

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_bad_messages_are_rejected_without_disturbing_the_run(tmp_path, run_ids):
    # leader batches of 4 rounds: enough leader requests inside the attacked rounds 2..30
    sc = make_scenario("paper-case-3", ["scenario.duration_s=1.2", "scenario.dt_s=0.02",
                                        "runtime.leader_batch_rounds=4"])
    rid = run_ids("inject")
    port = free_port()
    inj = Injector(rid, port, wire.Dims.of(sc))
    try:
        # --security off: every process links to this tap, which must reach each of them with
        # messages of every kind to test what their own validation rejects (with security on,
        # access control refuses most of them before they are decoded: tests/test_security.py)
        # paced at 0.4 × real time (50 ms a round): the copies that must land while their round
        # is still checked (CONFLICT_WINDOW rounds back) have 150 ms to, not the few ms a round
        # takes unpaced, which a loaded machine's injector fell behind by (all 29 copies on
        # ctrl/9 stale, "no follower '9'" never said)
        res = distributed_run(sc, tmp_path / "run", rid, also_connect=[loopback(port)], security=False, pace=0.4)
    finally:
        inj.close()
    assert res.error is None, res.error
    assert inj.sent > 100
    assert not compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref")).differs(0.0)
    events = (tmp_path / "run" / "logs" / "events.log").read_text()
    assert res.rejected["plant"] > 50 and res.rejected["agent-1"] > 20 and res.rejected["agent-2"] > 0
    assert res.rejected["leader"] > 20
    logged = events + _stderr_of(tmp_path / "run")
    for reason in ("stale message", "not msgpack", "schema version 99", "run 'someone-else'", "early message",
                   "sender 'agent-2' may not send on this key (only 'agent-3')", "no follower '9'",
                   "measurement for follower 1 on follower 2's key", "sender 'agent-1' may not send",
                   "sender 'agent-2' may not send on this key (only 'orchestrator')",
                   "sender 'plant' may not send on this key (only 'agent-2')"):
        assert reason in logged, reason
    # the plant subscribes only to the keys addressed to it: follower 1's measurement put on
    # follower 2's key reaches agent-2 (rejected above), never the plant
    assert not [ln for ln in logged.splitlines() if "[plant]" in ln and "/meas/" in ln]
    # a copy that arrives while its round is one the receiver still checks is a replay (dropped
    # before it is queued), one that arrives later is stale; rejections are reported as a count
    # per reason per second, so a reason shows once a second, not once a message;
    # field checks come after the round check, so which ones show depends on timing
    assert "an exact copy of a message already taken (a replay)" in logged and "stale message" in logged
    assert any(r in logged for r in ("'u' holds a non-finite", "'dims' = [3, 1, 2]", "names an agent outside"))


def _stderr_of(run_dir: Path) -> str:
    return "".join(p.read_text() for p in (run_dir / "logs").glob("*.err"))


def test_a_follower_with_another_scenario_is_named_with_the_reason(tmp_path, run_ids):
    """agent-2 started by hand with another scenario file (one override apart): its
    round-0 measurement fails the digest check, which no later message can repair, so it
    exits with status 2 and the run stops at round 0 naming it and the reason."""
    from zflock.core.scenario import write_scenario

    sc = make_scenario("paper-case-3", ["scenario.duration_s=0.5"])
    other = make_scenario("paper-case-3", ["scenario.duration_s=0.5", "law.gamma1=1.5"])
    rid = run_ids("digest")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    write_scenario(other, tmp_path / "other.toml")
    p_port, o_port = free_port(), free_port()
    bundle = tmp_path / "bundles" / "agent-2"
    cmd = [sys.executable, "-m", "agent", "--run", rid, "--scenario", str(tmp_path / "other.toml"), "--id", "2",
           "--connect", loopback(p_port, "tls"), "--connect", loopback(o_port, "tls"), "--tls-dir", str(bundle)]
    agent = StartedByHand(cmd, bundle / "agent-2.key", tmp_path / "agent-2.err", cwd=ROOT)
    try:
        res = distributed_run(sc, run_dir, rid, external=["agent-2"], plant_listen=[loopback(p_port, "tls")],
                              opts=ZenohOptions(listen=(loopback(o_port, "tls"),)), bundles=tmp_path / "bundles")
        assert agent.wait(timeout=20) == 2
    finally:
        agent.kill()
    assert res.error is not None and res.failed_process == "agent-2", (res.error, res.failed_process)
    assert "round 0" in res.error and "scenario digest" in res.error, res.error
    assert "scenario digest" in (tmp_path / "agent-2.err").read_text()
