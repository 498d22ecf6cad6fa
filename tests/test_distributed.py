"""The distributed runtime: separate OS processes over Zenoh give the in-process numbers
bit for bit; each follower is its own process; roles can be started by hand; user Zenoh
configuration and one-line errors.  Every test starts its own Zenoh peers on loopback
(free ports, no scouting, its own run id) and leaves no process behind."""
import json
import os
import subprocess
import sys

import psutil
import pytest

from distributed_helpers import StartedByHand, distributed_run, inproc_run
from zflock.store import open_run
from zflock.analysis.compare import compare_runs
from conftest import ROOT, make_scenario, zflock
from zflock.net.transport import TransportError, ZenohOptions, free_port, loopback, open_session, session_config


def short(name: str, rounds: int = 40, *extra: str):
    return make_scenario(name, [f"scenario.duration_s={rounds * 0.02}", "scenario.dt_s=0.02", *extra])


@pytest.mark.slow
@pytest.mark.parametrize("name, law, forkserver", [("paper-case-1", "A", True), ("paper-case-2", "B", False),
                                                   ("paper-case-3", "C", True)])
def test_distributed_equals_inproc_bit_for_bit_and_followers_are_processes(tmp_path, run_ids, name, law, forkserver):
    """Law B runs with every process started by ``subprocess`` (no fork server), A and C
    with the fork server (orchestrator/run/forkserver.py): the numbers must not care."""
    # the first telemetry batch (10 rounds) reaches the callback while ~990 rounds remain
    # (with the compiled kernels 200 rounds could be over, and the processes gone, by then)
    sc = short(name, 1000, "runtime.telemetry_batch_rounds=10")
    assert sc.law.kind == law
    seen = {}

    def look_at_process_tree(run, rounds_logged):
        if seen:
            return
        for nm, child in run.children.items():
            p = psutil.Process(child.pid)
            assert p.is_running() and p.status() != psutil.STATUS_ZOMBIE, nm
            parent = p.parent()
            if forkserver:  # a child of the run's fork server, itself a child of this process
                assert parent.pid == run.procs.forkserver.proc.pid and parent.ppid() == os.getpid(), nm
            else:
                assert parent.pid == os.getpid(), nm
            # what it writes to is its own log: the process is the role it claims to be
            seen[nm] = (p.pid, p.cmdline(), os.readlink(f"/proc/{p.pid}/fd/2"))

    rid = run_ids("eq")
    res = distributed_run(sc, tmp_path / "dist", rid, on_round=look_at_process_tree, forkserver=forkserver)
    assert res.error is None, res.error
    assert res.rounds == sc.rounds and set(res.exit_codes.values()) == {0}, (res.rounds, res.exit_codes)

    # while the run went, every follower was its own OS process, below the orchestrator
    agents = {nm: v for nm, v in seen.items() if nm.startswith("agent-")}
    assert sorted(agents) == [f"agent-{i}" for i in range(1, sc.n_followers + 1)]
    pids = [v[0] for v in seen.values()]
    assert len(set(pids)) == len(pids) == sc.n_followers + 2 and os.getpid() not in pids
    for nm, (_pid, cmd, stderr_path) in agents.items():
        assert stderr_path == str((tmp_path / "dist" / "logs" / f"{nm}.err").resolve()) and rid in " ".join(cmd)
        if not forkserver:
            assert cmd[cmd.index("--id") + 1] == nm.split("-")[1]
    listed = json.loads((tmp_path / "dist" / "logs" / "processes.json").read_text())
    assert {nm: v["pid"] for nm, v in listed.items()} == {nm: v[0] for nm, v in seen.items()}

    cmp = compare_runs(tmp_path / "dist", inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)
    assert cmp.rounds_a == cmp.rounds_b == sc.rounds
    dist, ref = open_run(tmp_path / "dist"), open_run(tmp_path / "ref")  # every stored array, bit for bit
    assert dist.quantities() == ref.quantities() and dist.complete and ref.complete
    for name in ref.quantities():
        assert dist.array(name).tobytes() == ref.array(name).tobytes(), name
    assert all(dist.final[name].tobytes() == ref.final[name].tobytes() for name in ref.final)


@pytest.mark.slow
def test_rounds_run_by_the_answer_thread_or_the_main_thread_give_the_in_process_numbers(tmp_path, run_ids):
    """The plant's round is started by the thread that takes the last answer when the next
    leader state is at hand, else by the main thread once it is (plant/process.py "Who
    runs a round"); with one leader state per batch, asked a round ahead, both happen in
    one run.  Where a round ran must not change a bit."""
    sc = short("paper-case-3", 300, "runtime.leader_batch_rounds=1")
    res = distributed_run(sc, tmp_path / "dist", run_ids("turns"))
    assert res.error is None and res.rounds == sc.rounds, res.error
    events = (tmp_path / "dist" / "logs" / "events.log").read_text()
    line = next(x for x in events.splitlines() if "[plant] info: 300 rounds in" in x)
    from_answer_thread = int(line.split("(")[1].split()[0])
    assert 0 < from_answer_thread < sc.rounds, line  # the last round always ends on the main thread
    cmp = compare_runs(tmp_path / "dist", inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)
    assert cmp.rounds_a == cmp.rounds_b == sc.rounds


@pytest.mark.slow
def test_zflock_run_is_distributed_and_compare_reports_differences(tmp_path, run_ids):
    rid = run_ids("cli")
    d, i, j = tmp_path / "d", tmp_path / "i", tmp_path / "j"
    common = ["--duration", "0.6", "--dt", "0.02", "--rerun", "off", "--quiet", "--no-figures"]
    r = zflock("run", "paper-case-3", *common, "--out", str(d), "--run-id", rid)
    assert r.returncode == 0, r.stderr
    summary = json.loads((d / "summary.json").read_text())
    assert summary["mode"] == "distributed" and summary["status"] == "ok" and summary["rounds"] == 30
    logs = d / "logs"
    for nm in ["plant", "leader"] + [f"agent-{k}" for k in range(1, 5)]:
        assert (logs / f"{nm}.out").exists() and (logs / f"{nm}.err").exists()
    events = (logs / "events.log").read_text()
    assert "[plant] info: 30 rounds in" in events and "[agent-3] info: stopping after 30 rounds" in events
    assert json.loads((logs / "distributed.json").read_text())["exit_codes"]["agent-1"] == 0

    assert zflock("run", "paper-case-3", *common, "--inproc", "--out", str(i)).returncode == 0
    r = zflock("compare", str(d), str(i))
    assert r.returncode == 0 and "bit for bit" in r.stdout, r.stdout
    assert zflock("run", "paper-case-3", *common, "--inproc", "--out", str(j),
                  "--set", "law.gamma1=0.01").returncode == 0
    r = zflock("compare", str(d), str(j))
    assert r.returncode != 0 and "differs" in r.stdout
    assert zflock("compare", str(d), str(j), "--tol", "1e6").returncode == 0


@pytest.mark.slow
def test_follower_started_by_hand_with_a_user_zenoh_config(tmp_path, run_ids):
    """One run spanning "machines": agent-2 is started by hand with endpoints and the
    certificate bundle the run wrote for it, like on another host, and every process
    reads the user's JSON5 Zenoh file."""
    sc = short("paper-case-1", 30)
    rid = run_ids("hand")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    from zflock.core.scenario import write_scenario

    write_scenario(sc, run_dir / "scenario.toml")
    user_cfg = tmp_path / "zenoh.json5"
    user_cfg.write_text("{\n  // the user's own settings, kept by every process\n"
                        "  transport: { link: { tx: { lease: 4000 } } },\n}\n")
    p_port, o_port = free_port(), free_port()
    bundle = tmp_path / "bundles" / "agent-2"
    cmd = [sys.executable, "-m", "orchestrator", "agent", "--run", rid, "--scenario", str(run_dir / "scenario.toml"),
           "--id", "2", "--connect", loopback(p_port, "tls"), "--connect", loopback(o_port, "tls"),
           "--zenoh-config", str(user_cfg), "--tls-dir", str(bundle)]
    agent = StartedByHand(cmd, bundle / "agent-2.key", tmp_path / "agent-2.err", cwd=ROOT)
    try:
        res = distributed_run(sc, run_dir, rid, external=["agent-2"], plant_listen=[loopback(p_port, "tls")],
                              opts=ZenohOptions(listen=(loopback(o_port, "tls"),), config_file=user_cfg),
                              bundles=tmp_path / "bundles")
        assert res.error is None, res.error
        assert agent.wait(timeout=10) == 0
    finally:
        agent.kill()
    assert "agent-2" not in res.exit_codes  # not ours to start
    assert not bundle.exists() and (run_dir / "certs" / "agent-2.pem").is_file()  # the key went with the run
    assert not compare_runs(run_dir, inproc_run(sc, tmp_path / "ref")).differs(0.0)
    assert "stopping after 30 rounds" in (tmp_path / "agent-2.err").read_text()


def test_session_config_keeps_user_settings_and_adds_ours(tmp_path):
    cfg_file = tmp_path / "z.json5"
    cfg_file.write_text('{ connect: { endpoints: ["tcp/10.1.2.3:7447"] }, '
                        'transport: { unicast: { qos: { enabled: true }, lowlatency: false }, '
                        'link: { tx: { lease: 4000 } } } }')
    c = session_config(ZenohOptions(connect=("tcp/127.0.0.1:9",), config_file=cfg_file))
    get = lambda k: json.loads(c.get_json(k))  # noqa: E731
    assert get("mode") == "peer" and get("scouting/multicast/enabled") is False
    assert get("connect/endpoints") == ["tcp/10.1.2.3:7447", "tcp/127.0.0.1:9"]
    assert get("transport/link/tx/lease") == 4000 and get("listen/endpoints") == []
    c = session_config(ZenohOptions(listen=("tcp/127.0.0.1:0",)))
    assert json.loads(c.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(c.get_json("transport/unicast/qos/enabled")) is False
    plain = session_config(ZenohOptions(tuned=False))
    assert json.loads(plain.get_json("transport/unicast/lowlatency")) is False
    # one file for every process: its listen endpoint serves the plant; followers only connect
    cfg_file.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:7450"] } }')
    hub = ZenohOptions(config_file=cfg_file)
    assert json.loads(session_config(hub).get_json("listen/endpoints")) == ["tcp/0.0.0.0:7450"]
    assert json.loads(session_config(hub.connecting_only()).get_json("listen/endpoints")) == []


def test_transport_errors_are_one_line(tmp_path):
    import socket

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', no_such_key: 1 }")
    with pytest.raises(TransportError) as e:
        session_config(ZenohOptions(config_file=bad))
    assert "no_such_key" in str(e.value) and "\n" not in str(e.value) and ".rs:" not in str(e.value)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        with pytest.raises(TransportError, match="address already in use"):
            open_session(ZenohOptions(listen=(loopback(busy),)))
    with pytest.raises(TransportError, match="cannot connect"):
        open_session(ZenohOptions(connect=(loopback(free_port()),), connect_timeout_ms=300))


@pytest.mark.slow
def test_cli_errors_are_one_line_without_traceback(tmp_path):
    import socket

    cases = [
        ("run", "no-such-scenario", "--rerun", "off", "--quiet"),
        ("run", "paper-case-1", "--rerun", "off", "--quiet", "--out", str(tmp_path / "nocfg"),
         "--zenoh-config", str(tmp_path / "missing.json5")),
        ("agent", "--run", "bad/run", "--scenario", "paper-case-1", "--id", "1"),
        ("agent", "--run", "ok-run", "--scenario", "paper-case-1", "--id", "9"),
    ]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        cases.append(("run", "paper-case-1", "--rerun", "off", "--quiet", "--duration", "0.1",
                      "--out", str(tmp_path / "busy"), "--listen", loopback(busy, "tls")))
        cases.append(("plant", "--run", "ok-run", "--scenario", "paper-case-1", "--listen", loopback(busy),
                      "--security", "off"))
        for args in cases:
            r = zflock(*args, timeout=60)
            assert r.returncode == 2, (args, r.returncode, r.stderr)
            lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
            assert len(lines) == 1 and "Traceback" not in r.stderr, (args, r.stderr)
            if "--listen" in args:
                assert "address already in use" in r.stderr, (args, r.stderr)
    assert "address already in use" in r.stderr


def test_missing_dependency_is_one_line(tmp_path):
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "zenoh.py").write_text("raise ModuleNotFoundError(\"No module named 'zenoh'\", name='zenoh')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(fake), str(ROOT)]))
    for cmd in ([sys.executable, "-m", "orchestrator", "agent", "--run", "r1", "--scenario", "paper-case-1",
                 "--id", "1"],
                [sys.executable, "-m", "agent", "--run", "r1", "--scenario", "paper-case-1", "--id", "1"],
                [sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--rerun", "off", "--quiet",
                 "--duration", "0.1", "--out", str(tmp_path / "run")]):
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and "zenoh" in lines[0], (cmd, r.stderr)


@pytest.mark.slow
def test_bench_writes_the_rows_it_prints(tmp_path):
    out = tmp_path / "bench.json"
    r = zflock("bench", "--followers", "2", "--rounds", "60", "--json", str(out), timeout=240)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert {row["mode"] for row in rows} == {"distributed", "inproc", "zenoh-floor"}
    for row in rows:
        assert set(row) == {"followers", "mode", "security", "rounds_per_s", "peak_rss_mb", "startup_s"}
        assert row["followers"] == 2
        assert (row["startup_s"] > 0) if row["mode"] == "distributed" else row["startup_s"] is None, row
        assert row["security"] == (None if row["mode"] == "inproc" else "on")  # secured by default, as `zflock run`
        assert row["rounds_per_s"] > 0 and 5 < row["peak_rss_mb"] < 2000
    assert "zenoh-floor" in r.stdout and "rounds/s" in r.stdout


def test_bench_repeat_keeps_one_row_per_mode(tmp_path):
    out = tmp_path / "bench.json"
    r = zflock("bench", "--followers", "2", "--rounds", "40", "--modes", "inproc", "--repeat", "2",
               "--json", str(out), timeout=120)
    assert r.returncode == 0, r.stderr
    assert "(1/2)" in r.stderr and "(2/2)" in r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 1 and rows[0]["mode"] == "inproc"
    bad = zflock("bench", "--repeat", "0", timeout=60)
    assert bad.returncode == 2 and "--repeat must be at least 1, got 0" in bad.stderr
    bad = zflock("bench", "--modes", "placed", timeout=60)
    assert bad.returncode == 2 and "--modes placed needs --cluster ADDRESS" in bad.stderr, bad.stderr
    bad = zflock("bench", "--cluster", "tls://10.0.0.1:8786", timeout=60)
    assert bad.returncode == 2 and "are for mode placed" in bad.stderr, bad.stderr


@pytest.mark.slow
def test_a_monitor_slower_than_the_run_loses_nothing(tmp_path, run_ids):
    """The plant may finish (and exit) long before the orchestrator has taken in its
    telemetry: the end of the run is the plant's end event, behind the backlog, not the
    plant process being gone."""
    import time

    sc = short("paper-case-3", 400, "runtime.telemetry_batch_rounds=10")

    class SlowMonitor:
        batches = 0

        def log_records(self, records):
            self.batches += 1
            time.sleep(0.05)  # 40 batches: ~2 s behind a run that takes well under 1 s

    mon = SlowMonitor()
    res = distributed_run(sc, tmp_path / "run", run_ids("slow"), monitor=mon)
    assert res.error is None, res.error
    assert res.rounds == sc.rounds and mon.batches >= 40
    assert not compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref")).differs(0.0)


@pytest.mark.slow
def test_a_plant_gone_by_the_time_its_end_event_is_read_is_not_a_failure(tmp_path, run_ids, monkeypatch):
    """The orchestrator may read the plant's "finished" event only after the plant process
    has exited (a busy orchestrator, e.g. recording the monitor); the run is still a
    success, not "plant exited unexpectedly".  Here every read of that event waits until
    the plant's exit status is in."""
    import time

    from orchestrator.run.distributed import DistributedRun

    handle = DistributedRun._handle_event

    def late(self, payload):
        ev = handle(self, payload)
        if ev is not None and ev.sender == "plant" and ev.kind == "finished":
            deadline = time.monotonic() + 10.0
            while self.children["plant"].popen.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
        return ev

    monkeypatch.setattr(DistributedRun, "_handle_event", late)
    sc = short("paper-case-1", 60)
    res = distributed_run(sc, tmp_path / "run", run_ids("late-end"))
    assert res.error is None, res.error
    assert res.rounds == sc.rounds
