"""A hand-driven FRI controller: a bare UDP socket that sends chosen datagrams to the client under test."""

from __future__ import annotations

import socket
import time

import numpy as np

from robot.fri import CommandDatagram, FRIBackend, FriControl, FriQuality, FriState, MeasurementDatagram, pose_to_frame

PUSH = np.array([5.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def make_backend(**overrides) -> FRIBackend:
    settings = dict(port=0, host="127.0.0.1", timeout=2.0, recovery_cycles=3)
    settings.update(overrides)
    return FRIBackend(**settings)


class HandController:
    """A bare controller socket: send chosen datagrams, receive whatever answer comes."""

    def __init__(self, backend: FRIBackend) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(0.1)
        self.target = backend.address

    def send(self, data: bytes) -> None:
        self.socket.sendto(data, self.target)

    def receive(self) -> CommandDatagram | None:
        try:
            return CommandDatagram.decode(self.socket.recvfrom(2048)[0])
        except TimeoutError:
            return None

    def close(self) -> None:
        self.socket.close()


def commanding_measurement(seq: int, **overrides) -> MeasurementDatagram:
    # A 1 s period keeps the client's silence detection (3 periods) out of these hand-paced exchanges.
    settings = dict(send_seq=seq, desired_msr_sample_time=1.0, state=FriState.CMD, quality=FriQuality.PERFECT,
                    power=0x7F, control=FriControl.CART_IMPEDANCE,
                    msr_cart_pos=pose_to_frame([0.5, 0.0, 0.25], [0, 0, 0, 1]))
    settings.update(overrides)
    return MeasurementDatagram(**settings)


def exchange(backend: FRIBackend, controller: HandController, datagrams, wrench: np.ndarray = PUSH) -> tuple:
    """Send ``datagrams`` at once, let the client tick once and answer; return (tick result, answer)."""
    for data in datagrams:
        controller.send(data)
    time.sleep(0.005)  # loopback delivery of all datagrams before the tick drains them
    ticked = backend.tick()
    if ticked:
        backend.send(wrench)
    return ticked, controller.receive()
