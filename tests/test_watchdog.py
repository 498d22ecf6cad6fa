"""zflock/net/transport.py ``Watchdog``: the plant's round bound.  It fires once per
deadline left in place, never while the deadline keeps moving (a round armed every few
ms), and wakes from a park (no deadline, or one it fired) when armed again."""
import threading
import time

from zflock.net.transport import Watchdog


class Waker:
    def __init__(self):
        self.times: list[float] = []
        self.event = threading.Event()

    def wake(self) -> None:
        self.times.append(time.monotonic())
        self.event.set()


def test_it_fires_once_for_a_deadline_left_in_place_and_never_while_it_moves():
    w = Waker()
    dog = Watchdog(w)
    try:
        t0 = time.monotonic()
        for _ in range(60):  # re-armed every 5 ms with a 50 ms bound: never overdue
            dog.arm(0.05)
            time.sleep(0.005)
        assert w.times == [] and not dog.expired()
        dog.arm(0.05)  # left in place: fires once, about 50 ms later
        assert w.event.wait(2.0)
        assert w.times[0] - t0 >= 0.05 and dog.expired()
        time.sleep(0.15)
        assert len(w.times) == 1  # once per deadline
        w.event.clear()
        dog.arm(0.03)  # after firing it is parked: a new deadline wakes it, and fires again
        assert w.event.wait(2.0) and len(w.times) == 2
        dog.disarm()
        assert not dog.expired()
        time.sleep(0.1)
        w.event.clear()
        dog.arm(0.02)  # parked with no deadline: armed again, it fires again
        assert w.event.wait(2.0) and len(w.times) == 3
    finally:
        dog.close()


def test_a_disarmed_watchdog_never_fires_and_close_ends_its_thread():
    w = Waker()
    dog = Watchdog(w)
    dog.arm(0.05)
    dog.disarm()
    time.sleep(0.15)
    assert w.times == [] and not dog.expired()
    dog.close()
    dog._thread.join(2.0)
    assert not dog._thread.is_alive()
