"""The session config without a user's file (one JSON text, parsed once: transport
``_own_config``) is the config the general path builds onto Zenoh's defaults
(``_onto_file(zenoh.Config(), opts)``), whole, for every kind of process and option; and
both refuse the same bad options with the same words."""
from __future__ import annotations

import json

import pytest
import zenoh

from zflock.net import transport
from zflock.net.security import Identity, RunCredentials
from zflock.net.transport import TransportError, ZenohOptions, session_config


def _whole(cfg: zenoh.Config) -> dict:
    return json.loads(str(cfg))


def _general(opts: ZenohOptions) -> zenoh.Config:
    return transport._onto_file(zenoh.Config(), opts)


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    names = ["plant", "leader", "orchestrator", "agent-1", "agent-3"]
    c = RunCredentials("r-own", names, cert_dir=tmp_path_factory.mktemp("certs"))
    yield c
    c.close()


def _cases(creds) -> list[ZenohOptions]:
    tls = creds.key_dir
    n = 3
    plant = Identity("plant", "r-own", n)
    return [
        ZenohOptions(),
        ZenohOptions(tuned=False),
        ZenohOptions(listen=("tcp/127.0.0.1:7001",)),
        ZenohOptions(connect=("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"), connect_timeout_ms=2500),
        ZenohOptions(connect=("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7001")),  # as given, twice
        ZenohOptions(listen=("tcp/127.0.0.1:7001",), accept_pending=500),
        ZenohOptions(listen=("tcp/127.0.0.1:7001",), accept_pending=50),  # below Zenoh's default: kept
        ZenohOptions(listen=("tcp/127.0.0.1:7001",), identity=Identity("plant", "r-own", 300)),  # N + margin
        ZenohOptions(listen=("tls/127.0.0.1:7001",), connect=("tls/127.0.0.1:7002",), tls_dir=tls, identity=plant),
        ZenohOptions(listen=("tls/127.0.0.1:7001",), tls_dir=tls, identity=plant, tuned=False, accept_pending=400),
        ZenohOptions(connect=("tls/127.0.0.1:7001", "tls/127.0.0.1:7002"), tls_dir=tls,
                     identity=Identity("agent-3", "r-own", n)),
        ZenohOptions(connect=("tls/127.0.0.1:7001",), tls_dir=tls, identity=Identity("leader", "r-own", n)),
        ZenohOptions(tls_dir=tls, identity=Identity("orchestrator", "r-own", n)),
    ]


def test_own_config_is_the_general_config_whole(creds):
    for opts in _cases(creds):
        own, general = _whole(session_config(opts)), _whole(_general(opts))
        assert own == general, opts
    # and the cases differ from each other where they should (the comparison sees the settings)
    seen = {json.dumps(_whole(session_config(o)), sort_keys=True) for o in _cases(creds)}
    assert len(seen) == len(_cases(creds)) - 1  # (accept_pending 50 below the default = no accept_pending)


def test_own_config_sets_what_the_module_promises(creds):
    opts = ZenohOptions(connect=("tls/127.0.0.1:7001",), tls_dir=creds.key_dir,
                        identity=Identity("agent-1", "r-own", 3))
    c = session_config(opts)
    get = lambda k: json.loads(c.get_json(k))  # noqa: E731
    assert get("mode") == "peer" and get("scouting/multicast/enabled") is False
    assert get("connect/exit_on_failure") is True and get("connect/timeout_ms") == transport.CONNECT_TIMEOUT_MS
    assert get("transport/unicast/lowlatency") is True and get("transport/unicast/qos/enabled") is False
    assert get("transport/link/protocols") == ["tls"] and get("transport/link/tls/enable_mtls") is True
    assert get("access_control/default_permission") == "deny" and get("access_control/enabled") is True
    assert get("listen/endpoints") == []


def test_own_config_refuses_what_the_general_path_refuses(creds, tmp_path):
    bad = [
        ZenohOptions(connect=("tcp/127.0.0.1:7001",), tls_dir=creds.key_dir, identity=Identity("agent-1", "r-own", 3)),
        ZenohOptions(listen=("udp/127.0.0.1:7001",), tls_dir=creds.key_dir, identity=Identity("plant", "r-own", 3)),
        ZenohOptions(connect=("tls/127.0.0.1:7001",), tls_dir=tmp_path, identity=Identity("agent-1", "r-own", 3)),
        ZenohOptions(connect=("tls/127.0.0.1:7001",), tls_dir=creds.key_dir),  # no identity
        ZenohOptions(connect=("tcp/127.0.0.1:7001",), tls_dir=tmp_path, identity=Identity("agent-1", "r-own", 3)),
        ZenohOptions(connect=("tls/127.0.0.1:7001",), tls_dir=creds.key_dir, identity=Identity("agent-2", "r-own", 3)),
    ]
    for opts in bad:
        with pytest.raises(TransportError) as own:
            session_config(opts)
        with pytest.raises(TransportError) as general:
            _general(opts)
        assert str(own.value) == str(general.value), opts


def test_a_role_waits_for_its_links_as_long_as_for_its_start_up():
    """A role process (load_role_inputs) gives Zenoh its start-up timeout to connect in,
    never less than the usual 10 s: 256 followers started at once on 2 loaded cores took
    more than 10 s to connect, and failed the run."""
    import agent.process
    from zflock.net.roleproc import load_role_inputs, role_parser

    parser = role_parser(agent.process.build_parser, "python -m agent")
    base = ["--run", "r-own", "--scenario", "swarm-16", "--id", "1", "--security", "off",
            "--connect", "tcp/127.0.0.1:7001"]
    for extra, want_ms in (([], 60_000), (["--startup-timeout", "30"], 30_000), (["--startup-timeout", "2"], 10_000),
                           (["--set", "runtime.startup_timeout_s=45"], 45_000)):
        sc, _, opts = load_role_inputs(parser.parse_args(base + extra))
        assert opts.connect_timeout_ms == want_ms, extra
        assert json.loads(session_config(opts).get_json("connect/timeout_ms")) == want_ms
