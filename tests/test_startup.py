"""Start-up of a large run (256 followers under 5 s): what a listener of the
run accepts at once (benchmarks/README.md, "Phase C" has the figures)."""
import json
import tempfile
from pathlib import Path

from zflock.net.security import Identity
from zflock.net.transport import ACCEPT_MARGIN, ZenohOptions, session_config


def test_a_listener_of_a_large_run_accepts_every_follower_at_once():
    """Zenoh closes, without a word, any link beyond ``accept_pending`` (100) in handshake
    at once, and the peer retries a second or more later: a listening process of a run
    with N followers takes N + ACCEPT_MARGIN; one that only connects, or a small run, keeps
    Zenoh's default, and a user's file that sets it wins."""
    def pending(**kw):
        return json.loads(session_config(ZenohOptions(**kw)).get_json("transport/unicast/accept_pending"))

    assert pending(listen=("tcp/127.0.0.1:9",), identity=Identity("plant", "r-ap", 256)) == 256 + ACCEPT_MARGIN
    assert pending(listen=("tcp/127.0.0.1:9",), accept_pending=300) == 300  # the orchestrator's own
    assert pending(connect=("tcp/127.0.0.1:9",), identity=Identity("agent-1", "r-ap", 256)) == 100
    assert pending(listen=("tcp/127.0.0.1:9",), identity=Identity("plant", "r-ap", 16)) == 100
    with tempfile.TemporaryDirectory() as tmp:
        user = Path(tmp) / "z.json5"
        user.write_text("{ transport: { unicast: { accept_pending: 120 } } }")
        assert pending(listen=("tcp/127.0.0.1:9",), identity=Identity("plant", "r-ap", 256), config_file=user) == 120
