"""Who may join a run and what each may send (zflock/net/security.py): the run's own CA
and certificates, their files and modes, the generated access control, and attacks on a
live default (secured) run — by outsiders with no certificate or one of another CA, and
by an insider holding a valid certificate of another role.  Each attack is refused at
connection or by access control, and the run finishes with numbers bit for bit equal to
the in-process run.  Every attacker here is a plain Zenoh session with no access control
of its own: only the run's honest processes enforce anything."""
import json
import os
import shutil
import stat
import threading
import time
from pathlib import Path

import pytest
from cryptography.exceptions import InvalidSignature
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from conftest import make_scenario
from distributed_helpers import distributed_run, inproc_run
from zflock.analysis.compare import compare_runs
from orchestrator.run.inproc import iter_rounds
from zflock.core.types import AgentOutput
from zflock.net import wire
from zflock.net.keys import RunKeys
from zflock.net.security import (
    Identity, RunCredentials, access_control, listener_sans, local_addresses, tls_config, tls_files,
)
from zflock.net.transport import TransportError, ZenohOptions, free_port, loopback, session_config


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# ----------------------------------------------------------------------------- certificates and files


def test_run_credentials_layout_modes_and_certificates(tmp_path):
    run_dir = tmp_path / "run"
    creds = RunCredentials("r-1", ["plant", "leader", "agent-1", "orchestrator"], cert_dir=run_dir / "certs",
                           external=["agent-2", "monitor"], sans=listener_sans([], ["10.9.8.7", "host-a.example"]),
                           bundles=tmp_path / "bundles")
    try:
        kd = creds.key_dir
        assert run_dir not in kd.parents and _mode(kd) == 0o700
        names = ["plant", "leader", "agent-1", "orchestrator", "agent-2", "monitor"]
        # the run directory keeps every certificate and no key
        assert sorted(p.name for p in (run_dir / "certs").iterdir()) == sorted(["ca.pem"] + [f"{n}.pem" for n in names])
        assert not any(b"PRIVATE KEY" in p.read_bytes() for p in run_dir.rglob("*") if p.is_file())
        for n in ["plant", "leader", "agent-1", "orchestrator"]:
            assert (_mode(kd / f"{n}.key") == 0o600
                    and (kd / f"{n}.pem").read_bytes() == (run_dir / "certs" / f"{n}.pem").read_bytes())
        for n in ["agent-2", "monitor"]:  # a bundle each, to copy to its host; not in the local key dir
            b = creds.bundle_dirs[n]
            assert b == tmp_path / "bundles" / n and _mode(b) == 0o700 and _mode(b / f"{n}.key") == 0o600
            assert sorted(p.name for p in b.iterdir()) == sorted(["ca.pem", f"{n}.pem", f"{n}.key"])
            assert not (kd / f"{n}.key").exists()
            tls_files(b, n)  # a usable bundle
        ca = _cert(run_dir / "certs" / "ca.pem")
        assert ca.version == x509.Version.v3
        assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
        assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign is True
        for n in names:
            c = _cert(run_dir / "certs" / f"{n}.pem")
            c.verify_directly_issued_by(ca)
            assert c.version == x509.Version.v3
            assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == n
            assert c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
            eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
            assert ExtendedKeyUsageOID.SERVER_AUTH in eku and ExtendedKeyUsageOID.CLIENT_AUTH in eku
            san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "::1", "10.9.8.7"}
            assert set(san.get_values_for_type(x509.DNSName)) >= {"localhost", "host-a.example"}
            assert isinstance(c.public_key(), ec.EllipticCurvePublicKey) and c.public_key().curve.name == "secp256r1"
        key_pem = (kd / "plant.key").read_bytes()
        assert key_pem.startswith(b"-----BEGIN PRIVATE KEY-----")  # PKCS#8
        other = RunCredentials("r-2", ["plant"], cert_dir=tmp_path / "other")
        other.close()
        with pytest.raises((ValueError, InvalidSignature)):  # another run's CA does not vouch for this run's processes
            _cert(run_dir / "certs" / "plant.pem").verify_directly_issued_by(_cert(tmp_path / "other" / "ca.pem"))
    finally:
        creds.close()
    assert not creds.key_dir.exists() and not (tmp_path / "bundles" / "agent-2").exists()
    assert (run_dir / "certs" / "plant.pem").is_file()


def test_listener_names_cover_what_others_dial():
    assert listener_sans([]) == ["127.0.0.1", "::1", "localhost"]
    assert "10.0.0.5" in listener_sans(["tls/10.0.0.5:7447"]) and "fd00::5" in listener_sans(["tls/[fd00::5]:7447"])
    wild = listener_sans(["tls/0.0.0.0:7447"], ["203.0.113.9"])
    assert set(local_addresses()) <= set(wild) and "203.0.113.9" in wild


def test_a_bundle_with_a_key_others_can_read_is_refused(tmp_path):
    creds = RunCredentials("r-3", ["agent-1"], cert_dir=tmp_path / "certs")
    try:
        os.chmod(creds.key_dir / "agent-1.key", 0o644)
        with pytest.raises(Exception, match="readable by others"):
            tls_files(creds.key_dir, "agent-1")
        with pytest.raises(Exception, match="no agent-2.pem"):
            tls_files(creds.key_dir, "agent-2")
    finally:
        creds.close()


# ----------------------------------------------------------------------------- access control


def _rules(acl: dict) -> dict[tuple[str, str, str], set[str]]:
    """(subject, flow, message) → key expressions allowed."""
    by_id = {r["id"]: r for r in acl["rules"]}
    out: dict = {}
    for pol in acl["policies"]:
        for subject in pol["subjects"]:
            for rid in pol["rules"]:
                r = by_id[rid]
                for flow in r["flows"]:
                    for msg in r["messages"]:
                        out.setdefault((subject, flow, msg), set()).update(r["key_exprs"])
    return out


def test_access_control_allows_exactly_the_flows_of_the_design():
    n, run = 3, "r-acl"
    k = RunKeys(run)
    acl = {name: access_control(Identity(name, run, n))
           for name in ["plant", "leader", "agent-1", "agent-2", "agent-3", "orchestrator", "monitor"]}
    for a in acl.values():
        assert a["enabled"] is True and a["default_permission"] == "deny"
        assert all(s["cert_common_names"] == [s["id"]] for s in a["subjects"])
        zenoh.Config().insert_json5("access_control", json.dumps(a))  # Zenoh takes it
    plant, orch, a2 = _rules(acl["plant"]), _rules(acl["orchestrator"]), _rules(acl["agent-2"])
    # the plant: follower i alone gets meas/i and may answer on ctrl/i, nothing else
    for i in (1, 2, 3):
        assert plant[f"agent-{i}", "egress", "put"] == {k.meas(i)}
        assert plant[f"agent-{i}", "ingress", "put"] == {k.ctrl(i)}
        assert plant[f"agent-{i}", "ingress", "declare_subscriber"] == {k.meas(i)}
        assert plant[f"agent-{i}", "ingress", "liveliness_token"] == {k.alive("agent", i)}
    assert plant["leader", "ingress", "put"] == {k.leader_state} and plant["leader", "egress", "put"] == {k.leader_req}
    # only the orchestrator stops a run, and pauses, steps or paces it
    assert plant["orchestrator", "ingress", "put"] == {k.event("orchestrator"), k.control}
    assert orch["plant", "egress", "put"] == {k.event("orchestrator"), k.control}
    for who in ("leader", "agent-1", "agent-2", "agent-3", "monitor"):
        assert k.control not in json.dumps(acl[who])
    assert plant["orchestrator", "egress", "put"] == {k.telemetry, k.event("plant")}
    assert plant["monitor", "egress", "put"] == {k.telemetry, k.event("plant")}
    # the orchestrator believes telemetry and the plant's events from the plant alone
    assert orch["plant", "ingress", "put"] == {k.telemetry, k.event("plant")}
    for who in ("leader", "agent-1", "agent-2", "agent-3"):
        assert orch[who, "ingress", "put"] == {k.event(who)}
    # a follower takes its measurement from the plant only, and sends only its own keys
    assert a2["plant", "ingress", "put"] == {k.meas(2)} and a2["plant", "egress", "put"] == {k.ctrl(2)}
    assert a2["orchestrator", "egress", "put"] == {k.event("agent-2")}
    assert ("orchestrator", "ingress", "put") not in a2  # nothing the orchestrator says reaches a follower
    assert a2["plant", "egress", "declare_subscriber"] == {k.meas(2)}
    assert a2["plant", "ingress", "liveliness_token"] == {k.alive("plant")}
    # the monitor reads and never speaks; no one accepts anything from it
    mon = _rules(acl["monitor"])
    assert not any(flow == "egress" and msg in ("put", "liveliness_token") for (_, flow, msg) in mon)
    for name, a in acl.items():
        assert not any(s == "monitor" and flow == "ingress" and msg in ("put", "liveliness_token")
                       for (s, flow, msg) in _rules(a)), name
    # nobody but plant, leader, agents, orchestrator, monitor is a subject anywhere
    assert {s["id"] for a in acl.values() for s in a["subjects"]} <= set(acl)


def test_session_config_secured_and_the_users_file_wins(tmp_path):
    creds = RunCredentials("r-cfg", ["agent-1"], cert_dir=tmp_path / "certs")
    try:
        me = Identity("agent-1", "r-cfg", 2)
        opts = ZenohOptions(connect=("tls/127.0.0.1:9",), tls_dir=creds.key_dir, identity=me)
        c = session_config(opts)
        get = lambda k: json.loads(c.get_json(k))  # noqa: E731
        assert get("transport/link/tls") | {} == {**get("transport/link/tls"),
                                                   **tls_config(tls_files(creds.key_dir, "agent-1"))}
        assert get("transport/link/tls/enable_mtls") is True and get("transport/link/protocols") == ["tls"]
        assert get("access_control/enabled") is True and get("access_control/default_permission") == "deny"
        assert opts.cli_args(endpoints=False) == ["--tls-dir", str(creds.key_dir)]  # a path, never the key
        assert ZenohOptions().cli_args() == ["--security", "off"]
        with pytest.raises(TransportError, match="every endpoint is tls/"):
            session_config(ZenohOptions(connect=("tcp/127.0.0.1:9",), tls_dir=creds.key_dir, identity=me))
        user = tmp_path / "z.json5"
        user.write_text('{ access_control: { enabled: true, default_permission: "allow" }, '
                        'transport: { link: { tls: { verify_name_on_connect: false } } } }')
        c = session_config(ZenohOptions(connect=("tls/127.0.0.1:9",), tls_dir=creds.key_dir, identity=me,
                                        config_file=user))
        assert json.loads(c.get_json("access_control")) == json.loads(zenoh.Config.from_file(str(user)).get_json(
            "access_control"))  # the user's own access control, untouched
        assert json.loads(c.get_json("transport/link/tls/verify_name_on_connect")) is False
        assert json.loads(c.get_json("transport/link/tls/enable_mtls")) is True
    finally:
        creds.close()


# ----------------------------------------------------------------------------- attacks on a live run


def _attacker(endpoints: list[str], tls: dict | None) -> zenoh.Session:
    """A plain Zenoh peer (no access control of its own) dialling ``endpoints``."""
    c = zenoh.Config()
    for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
                       ("listen/endpoints", []), ("connect/endpoints", endpoints),
                       ("connect/exit_on_failure", False), ("scouting/delay", 0)):
        c.insert_json5(key, json.dumps(value))
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(c)


def _long_run(rounds: int = 15000):
    # long enough (≥ 3 s on the 2-core machine) for the attacks to happen while it runs; a
    # stall ends it within the round and start-up bounds (each test bounds its own time).
    # (4000 rounds took under 3 s once rounds ran at 0.7 ms, and 6000 once they ran at
    # 0.3 ms: a full-suite run ended before the outsiders' 3 s of forging did, and
    # attack.rounds_at_end < sc.rounds failed; 15000 last ≥ 3 s up to 5000 rounds/s)
    return make_scenario("paper-case-1", [f"scenario.duration_s={rounds * 0.02}", "scenario.dt_s=0.02",
                                          "runtime.telemetry_batch_rounds=20", "runtime.round_timeout_s=5",
                                          "runtime.startup_timeout_s=20"])


@pytest.fixture(scope="module")
def long_reference(tmp_path_factory):
    """The in-process run of ``_long_run()`` (one for the module's attacked runs)."""
    return inproc_run(_long_run(), tmp_path_factory.mktemp("long-ref"))


class _Attack:
    """Runs ``body(stop_event)`` in a thread, started from the run's first telemetry
    batch; records how many rounds were logged when it ended."""

    def __init__(self, body):
        self.body = body
        self.thread = None
        self.error = None
        self.rounds_at_end = None
        self.run = None

    def on_round(self, run, rounds_logged):
        if self.thread is None and rounds_logged >= 1:
            self.run = run

            def go():
                try:
                    self.body(run)
                except BaseException as exc:  # noqa: BLE001 - reported by the test
                    self.error = exc
                self.rounds_at_end = run.telemetry.rounds_logged

            self.thread = threading.Thread(target=go, daemon=True)
            self.thread.start()

    def join(self):
        assert self.thread is not None, "the attack never started"
        self.thread.join(timeout=30)
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error


@pytest.mark.slow
def test_an_insider_with_another_roles_certificate_is_refused(tmp_path, run_ids, long_reference):
    """agent-2's valid certificate (stolen from the run's key directory) cannot read
    meas/3, answer for agent-3 on ctrl/3, forge the plant's 'finished' or 'abort', its
    telemetry, the leader's state, the orchestrator's stop, or agent-3's liveliness
    token, nor flood any of those keys with junk; the monitor's certificate reads at
    most telemetry and events and is heard by no one.  None of it reaches a decoder: the plant
    rejects nothing."""
    sc = _long_run()
    rid = run_ids("insider")
    keys = RunKeys(rid)
    p_port, o_port = free_port(), free_port()
    eps = [loopback(p_port, "tls"), loopback(o_port, "tls")]
    stolen = tmp_path / "stolen"
    got: dict[str, int] = {}  # "<who> <what it subscribed to>" -> samples received
    sent = {"n": 0}
    peers = {}
    records = [wire.pack_record(r) for r in iter_rounds(sc, 3)]

    keys_seen: dict[str, set] = {}  # who -> the keys of every sample it received

    def counter(label):
        got[label] = 0
        who = label.split()[0]
        keys_seen.setdefault(who, set())

        def cb(sample):
            got[label] += 1  # one Zenoh callback thread per session: no race on a label
            keys_seen[who].add(str(sample.key_expr)[len(keys.prefix) + 1:])
        return cb

    def body(run):
        stolen.mkdir(mode=0o700)
        for f in ("ca.pem", "agent-2.pem", "agent-2.key"):
            shutil.copy2(run.net.credentials.key_dir / f, stolen / f)
        a2 = _attacker(eps, tls_config(tls_files(stolen, "agent-2")))
        m = _attacker(eps, tls_config(tls_files(run.net.credentials.bundle_dirs["monitor"], "monitor")))
        try:
            own = counter("agent-2 meas/2")

            def forge(sample):  # race every real measurement of follower 2 with forgeries for its round
                own(sample)
                msg = wire.unpack(sample.payload.to_bytes())
                if msg.get("type") != "meas":
                    return
                k = msg["k"]
                out = AgentOutput(k, 3, (50.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (30.0,),
                                  (0.0,) * (sc.n_followers + 1), 0.0)
                forged = [(keys.ctrl(3), wire.encode_output(out, rid, sc.digest)),
                          (keys.leader_state, wire.encode_leader_states(
                              [st._replace(q=st.q + 5000.0) for st in (_leader(sc, j) for j in range(k + 1, k + 3))],
                              rid)),
                          (keys.telemetry, wire.encode_telemetry(records[:1], k, k, k // 20 + 1, rid)[0])]
                for key, payload in forged:
                    a2.put(key, payload)
                    m.put(key, payload)
                    sent["n"] += 2

            remote = {"allowed_origin": zenoh.Locality.REMOTE}  # not the attackers' own puts
            subs = [a2.declare_subscriber(keys.meas(2), forge, **remote),
                    a2.declare_subscriber(keys.meas(3), counter("agent-2 meas/3"), **remote),
                    a2.declare_subscriber(keys.everything, counter("agent-2 **"), **remote),
                    m.declare_subscriber(keys.telemetry, counter("monitor telemetry"), **remote),
                    m.declare_subscriber(keys.event_all, counter("monitor event/*"), **remote),
                    m.declare_subscriber(keys.everything, counter("monitor **"), **remote)]
            # 1000 junk messages in a burst on each key agent-2 may not send on
            denied = [keys.ctrl(3), keys.meas(1), keys.meas(3), keys.leader_req, keys.leader_state, keys.telemetry,
                      keys.event("plant"), keys.event("orchestrator"), keys.event("agent-3")]
            for _ in range(1000):
                for key in denied:
                    a2.put(key, os.urandom(64))
            sent["n"] += 1000 * len(denied)
            t_end = time.monotonic() + 2.0
            token = None
            while time.monotonic() < t_end:
                for s in (a2, m):
                    s.put(keys.event("plant"), wire.encode_event("finished", "forged end", run=rid, sender="plant",
                                                                 k=10, stats={"rounds": 10, "batches": 1,
                                                                              "loop_s": 0.1}))
                    s.put(keys.event("plant"), wire.encode_event("abort", "agent-3 failed", run=rid, sender="plant",
                                                                 level="error", who="agent-3"))
                    s.put(keys.event("orchestrator"), wire.encode_event("stop", "forged stop", run=rid,
                                                                        sender="orchestrator", level="error"))
                    sent["n"] += 3
                if token is None:  # agent-3 "joins" and "leaves" again and again
                    token = a2.liveliness().declare_token(keys.alive("agent", 3))
                else:
                    token.undeclare()
                    token = None
                time.sleep(0.05)
            peers["agent-2"], peers["monitor"] = len(a2.info.peers_zid()), len(m.info.peers_zid())
            for sub in subs:
                sub.undeclare()
        finally:
            a2.close()
            m.close()

    attack = _Attack(body)
    res = distributed_run(sc, tmp_path / "run", rid, plant_listen=[eps[0]], opts=ZenohOptions(listen=(eps[1],)),
                          external=["monitor"], on_round=attack.on_round)
    attack.join()
    assert res.error is None, res.error
    assert attack.rounds_at_end < sc.rounds  # the attack ran while the run did
    assert peers == {"agent-2": 2, "monitor": 2} and sent["n"] > 100  # both had links and sent plenty
    # agent-2's certificate reads meas/2 (its own), never meas/3 or anything else; the
    # monitor's reads telemetry and events, nothing else
    # (a sample that arrives is handed to every matching subscriber of the session, "**" too)
    assert got["agent-2 meas/2"] > 10 and got["agent-2 meas/3"] == 0 and keys_seen["agent-2"] == {"meas/2"}, got
    # (the plant's telemetry leaves on a session linked to the orchestrator alone, and peers
    # do not forward: docs/security.md — the monitor's identity may read, but is sent nothing)
    assert keys_seen["monitor"] <= {"telemetry", "event/plant", "event/orchestrator"}, keys_seen
    assert res.rejected.get("plant", 0) == 0 and res.rounds == sc.rounds
    key_dir = attack.run.net.credentials.key_dir
    for name, proc in json.loads((tmp_path / "run" / "logs" / "processes.json").read_text()).items():
        cmd = proc["cmd"]  # a path to the bundle on the command line, never key material
        assert cmd[cmd.index("--tls-dir") + 1] == str(key_dir) and "PRIVATE KEY" not in " ".join(cmd), name
    assert not key_dir.exists()  # the run's keys went with it (the bundles too)
    assert not attack.run.net.credentials.bundle_dirs["monitor"].exists()
    assert "rejected" not in (tmp_path / "run" / "logs" / "events.log").read_text()
    cmp = compare_runs(tmp_path / "run", long_reference)
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)


def _leader(sc, j):
    from leader.trajectories import leader_params_from_scenario, leader_state

    return leader_state(leader_params_from_scenario(sc), j)


@pytest.mark.slow
def test_outsiders_get_no_link_and_read_nothing(tmp_path, run_ids, long_reference):
    """With no certificate (plain tcp to the run's ports, as tests the before-stop hook;
    TLS without a client certificate) or with a certificate of another run's CA (named
    'plant'), a session gets no link: in 3 s it reads nothing, and what it puts is lost.
    The same plain session reads a --security off run's traffic (the check can fail)."""
    sc = _long_run()
    rid = run_ids("outsider")
    keys = RunKeys(rid)
    p_port, o_port = free_port(), free_port()
    eps = [loopback(p_port, "tls"), loopback(o_port, "tls")]
    other = RunCredentials("another-run", ["plant"], cert_dir=tmp_path / "other-certs")
    seen: dict[str, int] = {}
    peers: dict[str, int] = {}

    def body(run):
        ca = str(run.run_dir / "certs" / "ca.pem")
        outsiders = {
            "plain tcp": _attacker([e.replace("tls/", "tcp/") for e in eps], None),
            "tls, no certificate": _attacker(eps, {"root_ca_certificate": ca}),
            "another CA": _attacker(eps, tls_config(tls_files(other.key_dir, "plant"))),
        }
        try:
            for name, s in outsiders.items():
                seen[name] = 0
                s.declare_subscriber("zflock/**", lambda _s, name=name: seen.__setitem__(name, seen[name] + 1),
                                     allowed_origin=zenoh.Locality.REMOTE)
            for s in outsiders.values():  # a burst of junk on every key of the run
                for key in [keys.meas(1), keys.ctrl(1), keys.leader_req, keys.leader_state, keys.telemetry,
                            keys.event("plant"), keys.event("orchestrator")]:
                    for _ in range(300):
                        s.put(key, os.urandom(64))
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                for s in outsiders.values():
                    s.put(keys.event("plant"), wire.encode_event("finished", "forged end", run=rid, sender="plant"))
                    s.put(keys.event("orchestrator"), wire.encode_event("stop", "forged", run=rid,
                                                                        sender="orchestrator"))
                time.sleep(0.1)
            peers.update({name: len(s.info.peers_zid()) for name, s in outsiders.items()})
        finally:
            for s in outsiders.values():
                s.close()

    attack = _Attack(body)
    try:
        res = distributed_run(sc, tmp_path / "run", rid, plant_listen=[eps[0]], opts=ZenohOptions(listen=(eps[1],)),
                              on_round=attack.on_round)
        attack.join()
    finally:
        other.close()
    assert res.error is None, res.error
    assert attack.rounds_at_end < sc.rounds
    assert seen == {"plain tcp": 0, "tls, no certificate": 0, "another CA": 0}, seen
    assert peers == {"plain tcp": 0, "tls, no certificate": 0, "another CA": 0}, peers
    assert not compare_runs(tmp_path / "run", long_reference).differs(0.0)

    # the same outsider against a run with --security off reads its traffic
    sc_off = make_scenario("paper-case-1", ["scenario.duration_s=10", "scenario.dt_s=0.02"])
    rid = run_ids("outsider-off")
    p_port, o_port = free_port(), free_port()
    eps = [loopback(p_port), loopback(o_port)]
    seen_off = {"n": 0}

    def body_off(run):
        s = _attacker(eps, None)
        try:
            s.declare_subscriber("zflock/**", lambda _s: seen_off.__setitem__("n", seen_off["n"] + 1))
            time.sleep(0.5)
        finally:
            s.close()

    attack = _Attack(body_off)
    res = distributed_run(sc_off, tmp_path / "off", rid, plant_listen=[eps[0]], opts=ZenohOptions(listen=(eps[1],)),
                          on_round=attack.on_round, security=False)
    attack.join()
    assert res.error is None and seen_off["n"] > 0


@pytest.mark.slow
def test_contradicting_or_insecure_flags_are_one_line_errors(tmp_path):
    from conftest import zflock

    common = ["--rerun", "off", "--quiet", "--duration", "0.1"]
    cases = [
        (("run", "paper-case-1", *common, "--out", str(tmp_path / "a"), "--listen", "tcp/127.0.0.1:7"),
         "with --security on the endpoints are tls/HOST:PORT"),
        (("run", "paper-case-1", *common, "--out", str(tmp_path / "b"), "--security", "off", "--tls-san", "10.0.0.1"),
         "with --security off there are none"),
        (("agent", "--run", "r1", "--scenario", "paper-case-1", "--id", "1", "--connect", "tls/127.0.0.1:7"),
         "no certificate for agent-1: give --tls-dir DIR"),
        (("agent", "--run", "r1", "--scenario", "paper-case-1", "--id", "1", "--security", "off",
          "--tls-dir", str(tmp_path)), "contradict each other"),
        (("leader", "--run", "r1", "--scenario", "paper-case-1", "--tls-dir", str(tmp_path),
          "--connect", "tls/127.0.0.1:7"),
         "no ca.pem (the bundle of 'leader' holds ca.pem, leader.pem and leader.key)"),
    ]
    for args, text in cases:
        r = zflock(*args, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and text in lines[0], (args, r.stderr)


def test_bench_security_cost_pairs_each_secured_measurement_with_the_plain_one_after_it():
    from orchestrator.bench import security_cost

    rows = [{"followers": 4, "mode": "distributed", "security": "on", "rounds_per_s": 900.0},
            {"followers": 4, "mode": "distributed", "security": "off", "rounds_per_s": 1000.0}]
    assert security_cost(rows) == {(4, "distributed"): pytest.approx(1000 / 900 - 1)}
    # the machine slowed down between the pairs: each pair says 10 % (1.1 = off / on); the
    # fastest of each side would say 1000 / 550 - 1 = 82 %
    samples = {(4, "distributed", "on"): [550.0, 300.0, 200.0], (4, "distributed", "off"): [605.0, 330.0, 1000.0]}
    assert security_cost(rows, samples) == {(4, "distributed"): pytest.approx(0.1)}
