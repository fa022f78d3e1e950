"""The FRI client against hostile and faulty input, over real UDP sockets on loopback.

A hand-driven controller socket on 127.0.0.1 and a second sender on 127.0.0.2 (Linux
loopback accepts all of 127/8); the end-to-end runs through ``phasemodels reproduce``
are in ``test_fri_reproduction.py``.
"""

import socket
import time

import numpy as np
import pytest

from helpers.fri import PUSH, HandController, commanding_measurement, exchange, make_backend
from robot.backend import Ending
from robot.fri import pose_to_frame
from robot.safety import SafetyLimits

FAST = dict(desired_msr_sample_time=0.01)  # 10 ms cycles, as the KRC's
LIMITS = SafetyLimits.box([0.4, -0.1, 0.2], [0.6, 0.1, 0.3], 0.1)


class Forger(HandController):
    """A controller socket on another loopback address."""

    def __init__(self, backend, host: str = "127.0.0.2") -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind((host, 0))
        self.socket.settimeout(0.05)
        self.target = backend.address


@pytest.fixture
def guarded():
    """A client with plausibility limits, its controller and a forger on 127.0.0.2."""
    backend = make_backend(recovery_cycles=1, timeout=0.3, limits=LIMITS)
    controller, forger = HandController(backend), Forger(backend)
    yield backend, controller, forger
    forger.close()
    controller.close()
    backend.close()


def test_locks_onto_the_first_controller_and_ignores_everyone_else(guarded):
    backend, controller, forger = guarded
    assert exchange(backend, controller, [commanding_measurement(1).encode()])[0]
    assert backend.peer == controller.socket.getsockname()
    # The forger sends the next sequence number first, then the controller: only the controller counts.
    forger.send(commanding_measurement(2, msr_cart_pos=pose_to_frame([0.45, 0.0, 0.25], [0, 0, 0, 1])).encode())
    _, answer = exchange(backend, controller, [commanding_measurement(2).encode()])
    assert answer.refl_seq == 2 and backend.stats.foreign == 1
    np.testing.assert_allclose(backend.read().position, [0.5, 0.0, 0.25], atol=1e-7)  # the controller's, float32
    # A forger that is alone on the link is never answered: the tick waits out its timeout.
    forger.send(commanding_measurement(3).encode())
    assert not backend.tick() and backend.stats.foreign == 2
    assert forger.receive() is None and backend.stats.commands == 2


def test_a_second_socket_on_the_controller_host_is_foreign_too(guarded):
    backend, controller, _ = guarded
    exchange(backend, controller, [commanding_measurement(1).encode()])
    other = HandController(backend)  # 127.0.0.1, another port
    try:
        other.send(commanding_measurement(2).encode())
        assert not backend.tick() and other.receive() is None and backend.stats.foreign == 1
    finally:
        other.close()


def test_a_given_peer_is_the_only_one_heard():
    with make_backend(recovery_cycles=1, timeout=0.2, peer="127.0.0.2") as backend:
        controller, forger = HandController(backend), Forger(backend)
        try:
            controller.send(commanding_measurement(1, **FAST).encode())  # from 127.0.0.1: not the peer
            _, answer = exchange(backend, forger, [commanding_measurement(1, **FAST).encode()])
            assert answer.refl_seq == 1 and controller.receive() is None
            assert backend.stats.foreign == 1 and backend.peer == forger.socket.getsockname()
        finally:
            forger.close()
            controller.close()


@pytest.mark.parametrize(
    "overrides, reason",
    [(dict(msr_cart_pos=pose_to_frame([1e6, 0.0, 0.25], [0, 0, 0, 1])), "workspace limit"),
     (dict(est_ext_tcp_ft=np.array([1e6, 0.0, 0.0, 0.0, 0.0, 0.0])), "peak force limit"),
     (dict(est_ext_tcp_ft=np.array([0.0, 0.0, 0.0, 1e3, 0.0, 0.0])), "peak torque limit"),
     (dict(msr_cart_pos=pose_to_frame([0.55, 0.0, 0.25], [0, 0, 0, 1])), "speed limit")],
    ids=["x=1e6", "1e6 N", "1e3 N m", "5 cm in one cycle"],
)
def test_an_implausible_measurement_is_answered_by_a_hold_at_the_last_plausible_frame(guarded, overrides, reason):
    backend, controller, _ = guarded
    for seq in (1, 2):
        _, answer = exchange(backend, controller, [commanding_measurement(seq, timestamp=0.01 * seq, **FAST).encode()])
        assert answer.add_tcp_ft[0] == 5.0  # commanding
    bad = commanding_measurement(3, timestamp=0.03, **FAST, **overrides)
    controller.send(bad.encode())
    assert backend.tick()  # handed out once, so that the caller sees why the link ends ...
    answer = controller.receive()  # ... but already answered, in its own cycle, by a hold
    assert answer.refl_seq == 3
    np.testing.assert_array_equal(answer.add_tcp_ft, np.zeros(6))
    np.testing.assert_array_equal(answer.cart_pos, commanding_measurement(2).msr_cart_pos.astype(np.float32))
    assert backend.ending[0] is Ending.SAFETY and backend.ending[1].startswith(reason)
    backend.send(PUSH)  # the caller's own answer comes too late: nothing more goes out
    assert controller.receive() is None and backend.stats.unanswerable_sends == 1
    controller.send(commanding_measurement(4, timestamp=0.04, **FAST).encode())
    assert not backend.tick() and controller.receive() is None  # the link has ended for good
    assert backend.stats.implausible == 1


def test_an_implausible_first_measurement_is_not_answered(guarded):
    backend, controller, _ = guarded
    controller.send(commanding_measurement(1, msr_cart_pos=pose_to_frame([1e6, 0, 0], [0, 0, 0, 1])).encode())
    assert backend.tick() and controller.receive() is None  # no plausible frame to hold at
    assert backend.ending[0] is Ending.SAFETY and backend.stats.commands == 0


def test_close_after_a_force_command_answers_the_next_measurement_with_a_hold():
    backend = make_backend(recovery_cycles=1)
    controller = HandController(backend)
    try:
        _, answer = exchange(backend, controller, [commanding_measurement(1, **FAST).encode()])
        assert answer.add_tcp_ft[0] == 5.0
        controller.send(commanding_measurement(2, **FAST).encode())
        backend.close()
        hold = controller.receive()
        assert hold.refl_seq == 2
        np.testing.assert_array_equal(hold.add_tcp_ft, np.zeros(6))
    finally:
        controller.close()
        backend.close()


def test_silence_ends_tick_within_the_timeout_and_says_so(guarded):
    backend, controller, _ = guarded
    exchange(backend, controller, [commanding_measurement(1, **FAST).encode()])
    start = time.perf_counter()
    assert not backend.tick()
    # The 0.3 s timeout plus one 20 ms poll slice; 0.15 s more for a loaded machine.
    assert time.perf_counter() - start < 0.3 + 0.02 + 0.15
    assert backend.ending[0] is Ending.SILENCE
