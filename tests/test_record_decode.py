"""``wire.unpack_record`` checks a record's float arrays for finiteness in one pass
(zflock/net/wire/records.py): the field named is still the first problem in key order, whichever
field holds it and whatever comes after it."""
import numpy as np
import pytest

from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.net import wire
from zflock.net.wire import Dims, WireError

DIMS = Dims(n=4, p=3, n_params=1)
RNG = np.random.default_rng(7)


def _record() -> dict:
    r = lambda *s: RNG.normal(size=s)  # noqa: E731
    return {"k": 3, "t": 0.03, "final": False, "q": r(4, 3), "qd": r(4, 3), "q0": r(3), "qd0": r(3), "qdd0": r(3),
            "neighbours": [[0, 2], [1], [], [3]], "u": r(4, 3), "v": r(4, 3), "v_dot": r(4, 3), "s": r(4, 3),
            "theta_hat": r(4, 1), "alpha": r(4, 5), "beta": r(4)}


@pytest.mark.parametrize("key", [k for k in STATE_KEYS + CONTROL_KEYS])
def test_a_non_finite_number_is_named_in_whichever_field_it_is(key):
    rec = _record()
    bad = rec[key].copy()
    bad.flat[-1] = np.nan
    with pytest.raises(WireError, match=f"'{key}' holds a non-finite number"):
        wire.unpack_record(wire.pack_record(rec | {key: bad}), DIMS)


def test_the_first_problem_in_key_order_is_the_one_reported():
    rec = _record()
    inf = np.full((4, 3), np.inf)
    # a non-finite q (checked with the others, later) comes before a malformed u
    with pytest.raises(WireError, match="'q' holds a non-finite"):
        wire.unpack_record(wire.pack_record(rec | {"q": inf, "u": np.zeros((3, 3))}), DIMS)
    # and before a malformed α (sparse on the wire, decoded on its own path)
    with pytest.raises(WireError, match="'qd' holds a non-finite"):
        wire.unpack_record(wire.pack_record(rec | {"qd": inf, "alpha": RNG.normal(size=(4, 4))}), DIMS)
    # a malformed u comes before a non-finite v
    with pytest.raises(WireError, match="'u' has shape"):
        wire.unpack_record(wire.pack_record(rec | {"u": np.zeros((3, 3)), "v": inf}), DIMS)
    # several non-finite fields: the first
    with pytest.raises(WireError, match="'v' holds a non-finite"):
        wire.unpack_record(wire.pack_record(rec | {"v": inf, "s": inf, "beta": np.full(4, np.nan)}), DIMS)


def test_the_decoded_record_is_the_packed_one_bit_for_bit():
    rec = _record()
    back = wire.unpack_record(wire.pack_record(rec), DIMS)
    for key in STATE_KEYS + CONTROL_KEYS:
        assert back[key].shape == rec[key].shape and back[key].tobytes() == rec[key].tobytes(), key
    assert back["neighbours"] == rec["neighbours"] and (back["k"], back["t"], back["final"]) == (3, 0.03, False)
