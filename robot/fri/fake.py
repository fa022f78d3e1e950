"""A fake KUKA KRC speaking FRI 1.x on UDP, for tests, benchmarks and manual runs.

Each cycle the fake reads its plant (any ``robot.backend.Backend``), sends a
measurement datagram to the client, waits until the end of the cycle for the
answer, applies the answer's addTcpFT to the plant only in CMD mode, and ticks the
plant. The interface goes OFF -> MON -> CMD after a few cycles. Faults (drop,
duplicate, corrupt, reorder, delay) are injected with seeded probabilities, and
every datagram sent and command received is recorded so tests can check, e.g.,
that each command answers a measurement that was sent intact. A :class:`Replayer`
plays a forger elsewhere on the network.

Run ``python -m robot.fri.fake --port 49938 --cycle 0.01`` to drive a client by
hand with a ``PointMassPlant``; it prints its statistics as JSON when it ends.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from robot.backend import Backend, RobotReading
from robot.fri.datagrams import (
    COMMAND_LAYOUT,
    MEASUREMENT_LAYOUT,
    SEQUENCE_MODULUS,
    CommandDatagram,
    FriControl,
    FriQuality,
    FriState,
    Layout,
    MalformedDatagram,
    MeasurementDatagram,
    pose_to_frame,
    wrench_from_fri,
    wrench_to_fri,
)

_RECEIVE_BUFFER = 2048
_STATISTICS_WINDOW = 100  # the KRC averages its link statistics over the last 100 packets


class PointMassPlant:
    """A damped point mass with an optional horizontal floor: the smallest real plant.

    The damping stands in for the robot's own Cartesian impedance damping; the
    commanded force is the only other actuation. The floor (``z = floor_height``)
    pushes with a penalty spring-damper; the reported wrench is that contact force
    (the environment's wrench on the tool), plus optional Gaussian noise.
    Orientation stays fixed; commanded torques are ignored.

    Args:
        position: ``(3,)`` start position, m.
        mass: kg.  damping: N s/m.  control_period: integration step, s.
        floor_height: z of the floor, m, or ``None`` for free space.
        floor_stiffness: N/m.  floor_damping: N s/m.
        noise: standard deviation of the force reading, N.  seed: noise seed.
    """

    def __init__(
        self,
        position: np.ndarray = (0.5, 0.0, 0.3),
        mass: float = 2.0,
        damping: float = 40.0,
        control_period: float = 0.01,
        floor_height: float | None = None,
        floor_stiffness: float = 5000.0,
        floor_damping: float = 50.0,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        if mass <= 0 or damping < 0 or control_period <= 0 or floor_stiffness < 0 or floor_damping < 0 or noise < 0:
            raise ValueError("PointMassPlant: mass and control_period must be > 0; damping, floor gains, noise >= 0")
        self.position = np.array(position, dtype=np.float64)
        if self.position.shape != (3,):
            raise ValueError(f"PointMassPlant: position shape {self.position.shape}, expected (3,)")
        self.velocity = np.zeros(3)
        self.mass = mass
        self.damping = damping
        self.control_period = control_period
        self.floor_height = floor_height
        self.floor_stiffness = floor_stiffness
        self.floor_damping = floor_damping
        self.noise = noise
        self.time = 0.0
        self.commanded_force = np.zeros(3)
        self._rng = np.random.default_rng(seed)

    def contact_force(self) -> np.ndarray:
        """``(3,)`` force of the floor on the mass, N (zero out of contact; never pulls)."""
        if self.floor_height is None or self.position[2] >= self.floor_height:
            return np.zeros(3)
        depth = self.floor_height - self.position[2]
        normal = max(0.0, self.floor_stiffness * depth - self.floor_damping * self.velocity[2])
        return np.array([0.0, 0.0, normal])

    def tick(self) -> bool:
        """Advance one period (semi-implicit Euler); always ``True``."""
        force = self.commanded_force + self.contact_force() - self.damping * self.velocity
        self.velocity = self.velocity + force / self.mass * self.control_period
        self.position = self.position + self.velocity * self.control_period
        self.time += self.control_period
        return True

    def read(self) -> RobotReading:
        """Position, identity orientation, contact wrench (+ noise) and time."""
        wrench = np.concatenate([self.contact_force(), np.zeros(3)])
        if self.noise > 0:
            wrench[:3] += self._rng.normal(0.0, self.noise, 3)
        return RobotReading(self.time, self.position.copy(), np.array([0.0, 0.0, 0.0, 1.0]), wrench)

    def send(self, wrench: np.ndarray) -> None:
        """Set the commanded force from ``wrench`` ``(6,)``; torques are ignored."""
        wrench = np.asarray(wrench, dtype=np.float64)
        if wrench.shape != (6,):
            raise ValueError(f"PointMassPlant.send: wrench shape {wrench.shape}, expected (6,)")
        self.commanded_force = wrench[:3].copy()

    def close(self) -> None:
        """Nothing to release."""


@dataclass(frozen=True)
class Faults:
    """Per-datagram fault probabilities, drawn independently from the fake's seeded generator.

    ``drop``: not sent (or, for commands, ignored on arrival). ``duplicate``: sent twice
    (commands: processed twice). ``corrupt``: truncated, extended, header bytes flipped
    or a float replaced by NaN/inf, all of which validation detects (FRI has no
    checksum, so a flip that leaves a valid datagram is undetectable by design).
    ``reorder``: sent after the next cycle's datagram. ``delay``: sent ``delay_cycles``
    cycles later. Reorder and delay apply to measurements only.
    """

    drop: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    delay_cycles: int = 2

    def __post_init__(self) -> None:
        probabilities = (self.drop, self.duplicate, self.corrupt, self.reorder, self.delay)
        if not all(0.0 <= p <= 1.0 for p in probabilities) or self.delay_cycles < 1:
            raise ValueError(f"Faults: probabilities must lie in [0, 1] and delay_cycles >= 1, got {self}")


@dataclass(frozen=True)
class MeasurementRecord:
    """One measurement the fake produced.

    ``frame`` is the ``(3, 4)`` measured frame it carried; ``fault`` is ``""`` (sent
    on time, intact), ``"dropped"``, ``"silenced"``, ``"corrupted"``, ``"reordered"`` or
    ``"delayed"``; ``sent_at`` is the ``perf_counter`` time it left (``None`` if never).
    """

    seq: int
    cycle: int
    state: int
    frame: np.ndarray
    sent_at: float | None
    fault: str

    @property
    def intact(self) -> bool:
        """Whether the client received (or may receive) this datagram undamaged."""
        return self.fault in ("", "reordered", "delayed") and self.sent_at is not None


@dataclass
class CommandRecord:
    """One valid command the fake received, with what it made of it.

    ``cycle``: the fake's cycle when it arrived.
    ``answers_intact``: ``refl_seq`` names a measurement that was sent intact.
    ``on_time``: the first answer to the current cycle's measurement.
    ``applied``: its addTcpFT was applied to the plant (CMD mode).
    ``round_trip``: seconds from sending the measurement to receiving this answer.
    """

    cycle: int
    command: CommandDatagram
    answers_intact: bool
    on_time: bool
    applied: bool
    round_trip: float | None


@dataclass
class FakeStats:
    """Counters of the fake's link (measurements out, commands in)."""

    cycles: int = 0
    sent: int = 0
    dropped: int = 0
    silenced: int = 0
    duplicated: int = 0
    corrupted: int = 0
    reordered: int = 0
    delayed: int = 0
    commands: int = 0
    malformed_commands: int = 0
    dropped_commands: int = 0
    corrupted_commands: int = 0
    on_time: int = 0
    late: int = 0
    foreign: int = 0
    missing_answers: int = 0
    overruns: int = 0


@dataclass
class _Cycle:
    index: int
    seq: int
    state: int
    answer: CommandRecord | None = None


class FakeController:
    """A fake KRC on loopback driving ``plant`` through FRI datagrams, in a background thread.

    Args:
        plant: any ``Backend``; read and ticked once per cycle.
        client_address: where the client listens.
        cycle: seconds per cycle (the KRC's ``friOpen`` period).
        host: address to bind the fake's own socket (port chosen freely).
        off_cycles, monitor_cycles: cycles spent in OFF and MON before CMD.
        quality: reported link quality.  control: reported controller.
        start_seq: first measurement sequence number (to exercise the wrap at 65536).
        measurement_faults, command_faults: ``Faults`` for each direction.
        seed: seed of the fault generator.
        max_cycles: stop after this many cycles (``None``: until ``stop()`` or the plant's ``tick()`` is ``False``).
        listeners: called with every measurement datagram sent on time and intact, after sending it
            (e.g. a :class:`Replayer`).

    ``measurements`` keeps the latest record per sequence number (at most 65536),
    ``commands`` the latest ``max_records`` received commands.

    The plant is ticked once per ``cycle`` of wall-clock time; it integrates its own
    ``control_period``, so pass ``cycle=plant.control_period`` for real-time speed.
    """

    def __init__(
        self,
        plant: Backend,
        client_address: tuple[str, int] = ("127.0.0.1", 49938),
        cycle: float = 0.01,
        host: str = "127.0.0.1",
        off_cycles: int = 2,
        monitor_cycles: int = 5,
        quality: int = FriQuality.PERFECT,
        control: int = FriControl.CART_IMPEDANCE,
        start_seq: int = 0,
        measurement_faults: Faults = Faults(),
        command_faults: Faults = Faults(),
        seed: int = 0,
        max_cycles: int | None = None,
        max_records: int = 100_000,
        listeners: Sequence[Callable[[bytes], None]] = (),
    ) -> None:
        if cycle <= 0 or off_cycles < 0 or monitor_cycles < 0 or not 0 <= start_seq < SEQUENCE_MODULUS:
            raise ValueError("FakeController: cycle must be > 0, state cycles >= 0, start_seq in [0, 65535]")
        if command_faults.reorder or command_faults.delay:
            raise ValueError("FakeController: reorder and delay faults apply to measurements only")
        self.plant = plant
        self.client_address = client_address
        self.cycle = cycle
        self.off_cycles = off_cycles
        self.monitor_cycles = monitor_cycles
        self.quality = int(quality)
        self.control = int(control)
        self.start_seq = start_seq
        self.measurement_faults = measurement_faults
        self.command_faults = command_faults
        self.max_cycles = max_cycles
        self.listeners = list(listeners)
        self.stats = FakeStats()
        self.measurements: dict[int, MeasurementRecord] = {}
        self.commands: deque[CommandRecord] = deque(maxlen=max_records)
        self._rng = np.random.default_rng(seed)
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.bind((host, 0))
        self._socket.setblocking(False)
        self._stop = threading.Event()
        self._silent_until = 0.0
        self._thread: threading.Thread | None = None
        self._held: list[tuple[int, int, bytes]] = []
        self._answered: deque[bool] = deque(maxlen=_STATISTICS_WINDOW)
        self._round_trips: deque[float] = deque(maxlen=_STATISTICS_WINDOW)
        self._last_command_seq = 0
        self._current: _Cycle | None = None

    @property
    def address(self) -> tuple[str, int]:
        """The fake's own ``(host, port)``: the source of its measurements."""
        return self._socket.getsockname()

    @property
    def round_trip_times(self) -> np.ndarray:
        """``(n,)`` seconds from sending each measurement to receiving its on-time answer."""
        return np.array([r.round_trip for r in self.commands if r.on_time])

    def state_at(self, cycle: int) -> int:
        """Interface state in ``cycle``: OFF, then MON, then CMD."""
        if cycle < self.off_cycles:
            return FriState.OFF
        if cycle < self.off_cycles + self.monitor_cycles:
            return FriState.MON
        return FriState.CMD

    def silence(self, duration: float) -> None:
        """Drop every measurement for ``duration`` seconds from now (a pulled cable); thread-safe."""
        self._silent_until = time.perf_counter() + duration

    def start(self) -> FakeController:
        """Start cycling in a background thread."""
        if self._thread is not None:
            raise RuntimeError("FakeController.start: already started")
        self._thread = threading.Thread(target=self.run, name="fri-fake", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop cycling, wait for the thread and release the socket."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        self._socket.close()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end (``max_cycles`` reached); ``True`` if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def __enter__(self) -> FakeController:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def run(self) -> None:
        """The cycle loop (runs in the calling thread; ``start`` runs it in the background)."""
        next_start = time.perf_counter()
        cycle = 0
        while not self._stop.is_set() and (self.max_cycles is None or cycle < self.max_cycles):
            deadline = next_start + self.cycle
            plant_running = self._run_cycle(cycle, deadline)
            self.stats.cycles += 1
            if not plant_running:
                break
            cycle += 1
            next_start = deadline
            if time.perf_counter() > next_start + self.cycle:
                self.stats.overruns += 1
                next_start = time.perf_counter()

    def _run_cycle(self, cycle: int, deadline: float) -> bool:
        """One KRC cycle; returns the plant's ``tick()`` (``False``: the plant has ended)."""
        seq = (self.start_seq + cycle) % SEQUENCE_MODULUS
        state = self.state_at(cycle)
        self._current = _Cycle(cycle, seq, state)
        reading = self.plant.read()
        frame = pose_to_frame(reading.position, reading.orientation)
        self._emit(cycle, seq, state, frame, self._measurement(cycle, seq, state, frame, reading).encode())
        self._receive_until(deadline, stop_when_answered=True)
        answer = self._current.answer
        applied = answer is not None and state == FriState.CMD
        self.plant.send(wrench_from_fri(answer.command.add_tcp_ft) if applied else np.zeros(6))
        if applied:
            answer.applied = True
        self._answered.append(answer is not None)
        if answer is None:
            self.stats.missing_answers += 1
        plant_running = self.plant.tick()
        self._receive_until(deadline, stop_when_answered=False)
        return plant_running

    def _measurement(
        self, cycle: int, seq: int, state: int, frame: np.ndarray, reading: RobotReading
    ) -> MeasurementDatagram:
        answer_rate = float(np.mean(self._answered)) if self._answered else 0.0
        latency = float(np.mean(self._round_trips)) if self._round_trips else 0.0
        jitter = float(np.std(self._round_trips)) if self._round_trips else 0.0
        return MeasurementDatagram(
            send_seq=seq,
            refl_seq=self._last_command_seq,
            timestamp=cycle * self.cycle,
            state=state,
            quality=self.quality,
            desired_msr_sample_time=self.cycle,
            desired_cmd_sample_time=self.cycle,
            safety_limits=1.0,
            answer_rate=answer_rate,
            latency=latency,
            jitter=jitter,
            miss_rate=1.0 - answer_rate if self._answered else 0.0,
            miss_counter=self.stats.missing_answers,
            power=0x7F,
            control=self.control,
            msr_cart_pos=frame,
            cmd_cart_pos=frame,
            est_ext_tcp_ft=wrench_to_fri(reading.wrench),
        )

    def _emit(self, cycle: int, seq: int, state: int, frame: np.ndarray, data: bytes) -> None:
        """Send (or fault) this cycle's measurement, then release held ones that are due."""
        faults = self.measurement_faults
        draw = self._rng.random(5)
        record = MeasurementRecord(seq, cycle, state, frame, None, "")
        if time.perf_counter() < self._silent_until:
            self.stats.silenced += 1
            self.measurements[seq] = replace(record, fault="silenced")
        elif draw[0] < faults.drop:
            self.stats.dropped += 1
            self.measurements[seq] = replace(record, fault="dropped")
        elif draw[1] < faults.corrupt:
            self.stats.corrupted += 1
            self._send(corrupt(data, MEASUREMENT_LAYOUT, self._rng), replace(record, fault="corrupted"))
        elif draw[2] < faults.reorder:
            self.stats.reordered += 1
            self._held.append((cycle + 1, data, replace(record, fault="reordered")))
        elif draw[3] < faults.delay:
            self.stats.delayed += 1
            self._held.append((cycle + faults.delay_cycles, data, replace(record, fault="delayed")))
        else:
            self._send(data, record)
            for listener in self.listeners:
                listener(data)
            if draw[4] < faults.duplicate:
                self.stats.duplicated += 1
                self._sendto(data)
        due = [held for held in self._held if held[0] <= cycle]
        self._held = [held for held in self._held if held[0] > cycle]
        for _, held_data, held_record in due:
            self._send(held_data, held_record)

    def _send(self, data: bytes, record: MeasurementRecord) -> None:
        self.measurements[record.seq] = replace(record, sent_at=time.perf_counter())
        self._sendto(data)
        self.stats.sent += 1

    def _sendto(self, data: bytes) -> None:
        try:
            self._socket.sendto(data, self.client_address)
        except OSError:  # the client's port is closed: the datagram is lost, as on a real link
            pass

    def _receive_until(self, deadline: float, stop_when_answered: bool) -> None:
        while not self._stop.is_set():
            if stop_when_answered and self._current.answer is not None:
                return
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return
            readable, _, _ = select.select([self._socket], [], [], remaining)
            if not readable:
                return
            while True:
                try:
                    data, _ = self._socket.recvfrom(_RECEIVE_BUFFER)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP errors from an absent client
                    break
                self._on_command(data, time.perf_counter())

    def _on_command(self, data: bytes, received_at: float) -> None:
        faults = self.command_faults
        draw = self._rng.random(3)
        if draw[0] < faults.drop:
            self.stats.dropped_commands += 1
            return
        if draw[1] < faults.corrupt:
            self.stats.corrupted_commands += 1
            data = corrupt(data, COMMAND_LAYOUT, self._rng)
        for _ in range(2 if draw[2] < faults.duplicate else 1):
            self._process_command(data, received_at)

    def _process_command(self, data: bytes, received_at: float) -> None:
        try:
            command = CommandDatagram.decode(data)
        except MalformedDatagram:
            self.stats.malformed_commands += 1
            return
        self.stats.commands += 1
        self._last_command_seq = command.send_seq
        record = self.measurements.get(command.refl_seq)
        answers_intact = record is not None and record.intact
        if not answers_intact:
            self.stats.foreign += 1
        current = self._current
        on_time = answers_intact and command.refl_seq == current.seq and current.answer is None
        round_trip = received_at - record.sent_at if answers_intact else None
        command_record = CommandRecord(current.index, command, answers_intact, on_time, False, round_trip)
        if on_time:
            current.answer = command_record
            self.stats.on_time += 1
            self._round_trips.append(round_trip)
        else:
            self.stats.late += 1
        self.commands.append(command_record)


class Replayer:
    """A forger on another address: replays each measurement it is given with the next sequence number.

    Pass it as a ``FakeController`` listener. Its copies reach the client just after the
    real measurement and would be taken for the controller's next one by a client that
    listens to anyone; whatever the client sends to the forger stays in its socket
    (:meth:`received`).

    Args:
        client_address: where the client listens.
        host: the forger's own address (Linux loopback accepts all of 127/8).
    """

    def __init__(self, client_address: tuple[str, int], host: str = "127.0.0.2") -> None:
        self.client_address = client_address
        self.sent = 0
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.bind((host, 0))
        self._socket.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        """The forger's ``(host, port)``."""
        return self._socket.getsockname()

    def __call__(self, data: bytes) -> None:
        measurement = MeasurementDatagram.decode(data)
        forged = replace(measurement, send_seq=(measurement.send_seq + 1) % SEQUENCE_MODULUS)
        try:
            self._socket.sendto(forged.encode(), self.client_address)
            self.sent += 1
        except OSError:  # the client's port is closed
            pass

    def received(self) -> list[bytes]:
        """Every datagram that reached the forger so far."""
        datagrams = []
        while True:
            try:
                datagrams.append(self._socket.recv(_RECEIVE_BUFFER))
            except (BlockingIOError, InterruptedError):
                return datagrams
            except OSError:  # ICMP errors from a closed client port
                continue

    def close(self) -> None:
        """Release the socket."""
        self._socket.close()


def corrupt(data: bytes, layout: Layout, rng: np.random.Generator) -> bytes:
    """A damaged copy of ``data`` that validation must reject.

    One of: truncated, extended, a flipped byte in packetSize/datagramId, or one
    float overwritten with NaN or infinity.
    """
    kind = int(rng.integers(4))
    if kind == 0:
        return data[: int(rng.integers(len(data)))]
    if kind == 1:
        return data + rng.bytes(int(rng.integers(1, 17)))
    damaged = bytearray(data)
    if kind == 2:
        damaged[int(rng.integers(4, 8))] ^= int(rng.integers(1, 256))
    else:
        offset = int(rng.choice(layout.float_offsets))
        damaged[offset : offset + 4] = np.array([np.nan, np.inf, -np.inf][int(rng.integers(3))], "<f4").tobytes()
    return bytes(damaged)


def main(argv: list[str] | None = None) -> None:
    """Command line: drive a client at ``--host:--port`` with a point-mass plant."""
    parser = argparse.ArgumentParser(prog="python -m robot.fri.fake", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="client address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=49938, help="client UDP port (default 49938)")
    parser.add_argument("--cycle", type=float, default=0.01, help="cycle in seconds, 0.001..0.1 (default 0.01)")
    parser.add_argument("--cycles", type=int, default=None, help="stop after this many cycles (default: Ctrl-C)")
    parser.add_argument("--floor", type=float, default=None, help="height of a floor under the point mass, m")
    parser.add_argument("--drop", type=float, default=0.0, help="probability of dropping a measurement")
    parser.add_argument("--corrupt", type=float, default=0.0, help="probability of corrupting a measurement")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not 0.001 <= args.cycle <= 0.1:
        parser.error(f"--cycle {args.cycle}: FRI cycles lie in 0.001..0.1 s")
    plant = PointMassPlant(control_period=args.cycle, floor_height=args.floor)
    fake = FakeController(
        plant,
        (args.host, args.port),
        cycle=args.cycle,
        measurement_faults=Faults(drop=args.drop, corrupt=args.corrupt),
        seed=args.seed,
        max_cycles=args.cycles,
    )
    try:
        fake.run()
    except KeyboardInterrupt:
        pass
    finally:
        fake.stop()
    round_trips = fake.round_trip_times
    summary = {"stats": vars(fake.stats), "final_position": plant.position.tolist()}
    if round_trips.size:
        summary["round_trip_ms"] = {
            "median": float(np.median(round_trips) * 1e3),
            "p99": float(np.percentile(round_trips, 99) * 1e3),
            "n": int(round_trips.size),
        }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
