"""The FRI client over real UDP sockets on loopback: a hand-driven controller socket, then the fake KRC.

Every wait is bounded by a short timeout; ports are picked by binding to port 0.
"""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from helpers.fri import PUSH, HandController, commanding_measurement, exchange, make_backend
from robot.backend import Backend
from robot.fri import CARTESIAN_IMPEDANCE_FLAGS, FRIBackend, FriControl, FriQuality, FriState
from robot.fri.fake import FakeController, Faults, PointMassPlant


@pytest.fixture
def link():
    backend = make_backend(recovery_cycles=1, timeout=0.3)
    controller = HandController(backend)
    yield backend, controller
    controller.close()
    backend.close()


def test_fri_backend_implements_the_backend_protocol(link):
    assert isinstance(link[0], Backend)


def test_answer_echoes_sequence_and_carries_the_wrench_in_command_mode(link):
    backend, controller = link
    ticked, answer = exchange(backend, controller, [commanding_measurement(41).encode()])
    assert ticked and answer.refl_seq == 41 and answer.send_seq == 1
    assert answer.cmd_flags == CARTESIAN_IMPEDANCE_FLAGS
    np.testing.assert_array_equal(answer.cart_stiffness, np.zeros(6))
    np.testing.assert_allclose(answer.cart_damping, np.full(6, 0.7), rtol=1e-7)  # 0.7 rounded to float32
    np.testing.assert_array_equal(answer.add_tcp_ft, [5, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(answer.cart_pos, commanding_measurement(41).msr_cart_pos.astype(np.float32))
    reading = backend.read()
    np.testing.assert_allclose(reading.position, [0.5, 0.0, 0.25], atol=1e-7)  # float32 on the wire
    np.testing.assert_allclose(reading.orientation, [0, 0, 0, 1], atol=1e-7)
    assert reading.time == 0.0


def test_wrench_order_is_converted_for_reading_and_sending(link):
    backend, controller = link
    measurement = commanding_measurement(1, est_ext_tcp_ft=np.array([1.0, 2.0, 3.0, 6.0, 5.0, 4.0]))
    _, answer = exchange(backend, controller, [measurement.encode()], wrench=np.array([1.0, 2, 3, 0.1, 0.2, 0.3]))
    np.testing.assert_array_equal(backend.read().wrench, [1, 2, 3, 4, 5, 6])
    np.testing.assert_allclose(answer.add_tcp_ft, [1, 2, 3, 0.3, 0.2, 0.1], rtol=1e-7)  # float32


@pytest.mark.parametrize(
    "overrides",
    [dict(state=FriState.MON), dict(state=FriState.OFF), dict(quality=FriQuality.BAD), dict(power=0),
     dict(error=1), dict(control=FriControl.JOINT_IMPEDANCE)],
    ids=["monitor", "off", "bad-quality", "power-off", "drive-error", "joint-impedance"],
)
def test_holds_unless_commanding_is_allowed(link, overrides):
    backend, controller = link
    measurement = commanding_measurement(7, **overrides)
    _, answer = exchange(backend, controller, [measurement.encode()])
    assert answer.refl_seq == 7
    np.testing.assert_array_equal(answer.add_tcp_ft, np.zeros(6))
    np.testing.assert_array_equal(answer.cart_pos, measurement.msr_cart_pos.astype(np.float32))
    assert backend.stats.hold_commands == 1 and backend.stats.force_commands == 0


def test_malformed_datagrams_are_never_answered(link):
    backend, controller = link
    good = commanding_measurement(10).encode()
    bad_id = bytearray(good)
    bad_id[6] ^= 0xFF
    nan = bytearray(good)
    nan[500:504] = np.float32(np.nan).tobytes()
    ticked, answer = exchange(backend, controller, [good[:-1], good + b"\0", bytes(bad_id), bytes(nan)])
    assert not ticked and answer is None  # timeout 0.3 s of nothing valid
    assert backend.stats.malformed == 4 and backend.stats.commands == 0
    assert any("non-finite value in est_ext_tcp_ft" in reason for reason in backend.stats.malformed_reasons)


def test_duplicated_and_late_measurements_are_discarded(link):
    backend, controller = link
    exchange(backend, controller, [commanding_measurement(10).encode()])
    # A duplicate of 10 and a late 9 arrive, then 11: only 11 is answered, and with force (no gap).
    datagrams = [commanding_measurement(s).encode() for s in (10, 9, 11)]
    _, answer = exchange(backend, controller, datagrams)
    assert answer.refl_seq == 11 and answer.add_tcp_ft[0] == 5.0
    assert controller.receive() is None
    assert (backend.stats.duplicated, backend.stats.late, backend.stats.commands) == (1, 1, 2)


def test_a_short_gap_keeps_force_and_a_long_gap_disables_it_until_recovery():
    backend = make_backend(recovery_cycles=3, max_misses=3)
    controller = HandController(backend)
    try:
        answers = [exchange(backend, controller, [commanding_measurement(s).encode()])[1] for s in (1, 2, 3, 4)]
        assert [a.add_tcp_ft[0] for a in answers] == [0, 0, 5, 5]  # force after 3 healthy cycles
        assert exchange(backend, controller, [commanding_measurement(6).encode()])[1].add_tcp_ft[0] == 5  # 1 missed
        assert exchange(backend, controller, [commanding_measurement(7).encode()])[1].add_tcp_ft[0] == 5
        # 3 missed in a row: force off until 3 gap-free cycles.
        forces = [exchange(backend, controller, [commanding_measurement(s).encode()])[1].add_tcp_ft[0]
                  for s in (11, 12, 13, 14)]
        assert forces == [0, 0, 5, 5]
        assert backend.stats.missed == 4 and backend.stats.link_losses == 1
    finally:
        controller.close()
        backend.close()


def test_a_controller_restart_is_followed_after_max_misses_cycles_of_older_datagrams(link):
    backend, controller = link
    fast = dict(desired_msr_sample_time=0.01)  # silence detection after 3 x 10 ms
    exchange(backend, controller, [commanding_measurement(100, **fast).encode()])
    ticked, answer = exchange(backend, controller, [commanding_measurement(5, **fast).encode()])
    assert not ticked and answer is None and backend.stats.late == 1  # older than 100: not answered
    ticked, answer = exchange(backend, controller, [commanding_measurement(6, **fast).encode()])
    assert ticked and answer.refl_seq == 6 and backend.stats.resyncs == 1


def test_datagrams_from_another_host_are_ignored_when_the_controller_is_named():
    with make_backend(peer="127.0.0.2", timeout=0.2) as backend:
        controller = HandController(backend)  # sends from 127.0.0.1
        try:
            ticked, answer = exchange(backend, controller, [commanding_measurement(1).encode()])
        finally:
            controller.close()
    assert not ticked and answer is None and backend.stats.foreign == 1


def test_newest_of_queued_measurements_is_answered_and_counted_as_skipped(link):
    backend, controller = link
    exchange(backend, controller, [commanding_measurement(1).encode()])
    _, answer = exchange(backend, controller, [commanding_measurement(s).encode() for s in (2, 3)])
    assert answer.refl_seq == 3 and answer.add_tcp_ft[0] == 5  # 2 went unanswered; 3 is fresh, so its force goes out
    assert backend.stats.skipped == 1 and backend.stats.missed == 0


def test_force_is_clamped_to_the_limits():
    backend = make_backend(recovery_cycles=1, max_force=20.0, max_torque=2.0)
    controller = HandController(backend)
    try:
        _, answer = exchange(backend, controller, [commanding_measurement(1).encode()],
                             wrench=np.array([300.0, 400.0, 0.0, 0.0, 0.0, 10.0]))
        # Direction kept, norms at the limits; float32 rounding (relative 6e-8) explains the tolerance.
        np.testing.assert_allclose(answer.add_tcp_ft, [12.0, 16.0, 0.0, 2.0, 0.0, 0.0], rtol=1e-6)
        assert backend.stats.clamped == 2
    finally:
        controller.close()
        backend.close()


def test_bad_wrench_arguments(link):
    backend, controller = link
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        backend.send(np.zeros(3))
    backend.send(PUSH)  # nothing to answer yet: ignored, counted
    assert backend.stats.unanswerable_sends == 1 and controller.receive() is None
    controller.send(commanding_measurement(1).encode())
    assert backend.tick()
    with pytest.raises(ValueError, match="non-finite wrench"):
        backend.send(np.array([np.nan, 0, 0, 0, 0, 0]))
    answer = controller.receive()  # the hold went out before the error
    np.testing.assert_array_equal(answer.add_tcp_ft, np.zeros(6))
    with make_backend() as fresh, pytest.raises(RuntimeError, match="call tick"):
        fresh.read()


def test_tick_returns_false_after_its_timeout_and_when_stopped():
    with make_backend(timeout=0.2) as backend:
        start = time.perf_counter()
        assert not backend.tick()
        elapsed = time.perf_counter() - start
        assert 0.2 <= elapsed < 0.4  # the timeout plus one 20 ms poll slice and scheduling slack
    with make_backend(timeout=5.0) as backend:
        threading.Timer(0.05, backend.stop).start()
        start = time.perf_counter()
        assert not backend.tick()
        assert time.perf_counter() - start < 1.0  # stop() ends the wait, far inside the 5 s timeout
    with pytest.raises(ValueError, match="max_misses"):
        FRIBackend(port=0, host="127.0.0.1", max_misses=0)


# -- against the fake controller ---------------------------------------------------------


def drive(backend: FRIBackend, fake: FakeController, wrench=PUSH, on_tick=None) -> int:
    """The sequencer's loop until the fake ends: tick, read, send ``wrench``; returns ticks."""
    ticks = 0
    with fake:
        # End the loop as soon as the fake has run its cycles, rather than waiting out the timeout.
        threading.Thread(target=lambda: (fake.wait(), backend.stop()), daemon=True).start()
        while backend.tick():
            backend.read()
            backend.send(wrench)
            ticks += 1
            if on_tick is not None:
                on_tick(ticks)
    return ticks


def test_counters_are_echoed_across_the_wrap_at_65536():
    with make_backend(first_sequence=65533) as backend:
        fake = FakeController(PointMassPlant(), backend.address, cycle=0.01, start_seq=65530, max_cycles=15)
        echoed = []
        drive(backend, fake, on_tick=lambda _: echoed.append(backend.measurement.refl_seq))
    refl = [r.command.refl_seq for r in fake.commands]
    own = [r.command.send_seq for r in fake.commands]
    assert all(r.answers_intact for r in fake.commands)
    # On an idle machine refl is exactly 65530..65535, 0..8; a loaded one may skip a late cycle, so check
    # the properties: strictly increasing across the wrap, and both sides of it covered.
    assert all(1 <= (b - a) % 65536 <= 3 for a, b in zip(refl, refl[1:]))
    assert refl[0] >= 65530 and refl[-1] <= 8 and len(refl) >= 10
    assert own == [(65534 + k) % 65536 for k in range(len(own))]  # the client's counter wraps too
    # Each measurement reflects a command the client sent before it (the first one has none yet).
    assert echoed[0] == 0 and set(echoed[1:]) <= set(own)


@pytest.fixture(scope="module")
def push_run():
    """A point mass pushed with +5 N in x: OFF for 2 cycles, MON for 5, then CMD."""
    plant = PointMassPlant(position=(0.5, 0.0, 0.3))
    start = plant.position.copy()
    with make_backend(recovery_cycles=3) as backend:
        fake = FakeController(plant, backend.address, cycle=0.01, off_cycles=2, monitor_cycles=5, max_cycles=60)
        drive(backend, fake)
    return plant, start, fake


def test_mirrors_the_measured_frame_and_sends_no_force_before_command_mode(push_run):
    _, start, fake = push_run
    before = [r for r in fake.commands if fake.measurements[r.command.refl_seq].state != FriState.CMD]
    assert len(before) >= 5  # 7 on an idle machine; a loaded one may skip a cycle
    for record in before:
        np.testing.assert_array_equal(record.command.add_tcp_ft, np.zeros(6))
        np.testing.assert_array_equal(record.command.cart_pos,
                                      fake.measurements[record.command.refl_seq].frame.astype(np.float32))
        assert not record.applied
    assert fake.measurements[7].state == FriState.CMD
    np.testing.assert_array_equal(fake.measurements[7].frame[:, 3], start)  # nothing moved the plant before CMD


def test_commanded_force_reaches_the_plant_and_moves_it(push_run):
    plant, start, fake = push_run
    applied = [r for r in fake.commands if r.applied and r.command.add_tcp_ft[0] == 5.0]
    assert len(applied) >= 40  # 53 CMD cycles less 3 of recovery; allow holds from scheduling hiccups
    displacement = plant.position - start
    # 5 N on 2 kg with 40 N s/m damping for ~0.5 s moves ~5.9 cm; only x is pushed.
    assert displacement[0] > 0.03
    np.testing.assert_array_equal(displacement[1:], [0.0, 0.0])


def test_lossy_link_completes_and_never_answers_a_corrupted_measurement():
    faults = Faults(drop=0.05, corrupt=0.01)
    plant = PointMassPlant(floor_height=0.25, position=(0.5, 0.0, 0.3))
    with make_backend(timeout=2.0, recovery_cycles=5) as backend:
        fake = FakeController(plant, backend.address, cycle=0.01, measurement_faults=faults,
                              command_faults=faults, seed=3, max_cycles=300)
        start = time.perf_counter()
        ticks = drive(backend, fake, wrench=np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0]))
        elapsed = time.perf_counter() - start
    stats = fake.stats
    assert stats.cycles == 300 and elapsed < 8.0  # 3 s on an idle machine; a loaded fake overruns cycles
    assert stats.dropped > 0 and stats.corrupted > 0 and stats.corrupted_commands > 0  # the faults did happen
    assert backend.stats.malformed == stats.corrupted  # every corrupted measurement was caught
    assert stats.malformed_commands == stats.corrupted_commands
    assert stats.foreign == 0 and all(r.answers_intact for r in fake.commands)
    assert ticks == backend.stats.accepted == backend.stats.commands
    # A force goes out only in answer to a measurement that arrived intact and in CMD.
    for record in fake.commands:
        if record.command.add_tcp_ft[2] != 0.0:
            seq = record.command.refl_seq
            assert fake.measurements[seq].state == FriState.CMD and fake.measurements[seq].fault == ""
    # Idle machine: ~270 of 300 carry force (~6 % lost, plus recoveries after three in a row);
    # a machine loaded by other jobs makes the client skip cycles, so only ask for a third.
    assert backend.stats.force_commands > 100
    # Pressed into the floor by -10 N: 2 mm deep at rest against 5000 N/m.
    assert min(r.frame[2, 3] for r in fake.measurements.values()) < 0.249


def test_duplicated_reordered_and_delayed_measurements_are_not_answered():
    faults = Faults(duplicate=0.1, reorder=0.05, delay=0.05)
    with make_backend() as backend:
        fake = FakeController(PointMassPlant(), backend.address, cycle=0.01, measurement_faults=faults,
                              seed=5, max_cycles=150)
        drive(backend, fake)
    assert fake.stats.duplicated > 0 and fake.stats.reordered > 0 and fake.stats.delayed > 0
    assert backend.stats.duplicated == fake.stats.duplicated
    # Loopback keeps the sending order: a datagram sent after a newer one arrives late and is discarded.
    sent = sorted((r for r in fake.measurements.values() if r.sent_at is not None), key=lambda r: r.sent_at)
    newest_before = np.maximum.accumulate([-1] + [r.seq for r in sent])[:-1]  # no wrap in 150 cycles from 0
    out_of_order = {r.seq for r, newest in zip(sent, newest_before) if r.seq < newest}
    assert out_of_order and backend.stats.late == len(out_of_order)
    answered = {r.command.refl_seq for r in fake.commands}
    assert not answered & out_of_order
    assert fake.stats.foreign == 0


def test_silent_controller_stops_force_within_max_misses_cycles_and_recovers():
    cycle, max_misses, recovery = 0.01, 3, 5
    with make_backend(max_misses=max_misses, recovery_cycles=recovery, timeout=2.0) as backend:
        fake = FakeController(PointMassPlant(), backend.address, cycle=cycle, off_cycles=0, monitor_cycles=0,
                              max_cycles=60)
        last_force_at, disabled_at = [], []
        watching = threading.Event()

        def watch():
            while watching.is_set():
                if last_force_at and not backend.force_enabled and not disabled_at:
                    disabled_at.append(time.perf_counter())
                time.sleep(0.001)

        def on_tick(ticks):
            if backend.commanding:
                last_force_at[:] = [time.perf_counter()]
            if ticks == 20:
                watching.set()
                threading.Thread(target=watch, daemon=True).start()
                fake.silence(0.15)

        drive(backend, fake, on_tick=on_tick)
        watching.clear()
    assert disabled_at, "force was never disabled during the silence"
    # Disabled max_misses cycles (30 ms) after the last measurement; 70 ms slack for a loaded machine.
    assert disabled_at[0] - last_force_at[0] < max_misses * cycle + 0.07
    silenced = [s for s, r in fake.measurements.items() if r.fault == "silenced"]
    assert len(silenced) >= 10  # 0.15 s at 10 ms per cycle
    after = [r.command.add_tcp_ft[0] for r in fake.commands if r.command.refl_seq > max(silenced)]
    # The first measurement after the silence starts the recovery count; force returns at the recovery-th
    # (later if the loaded machine makes the client skip one).
    assert after[: recovery - 1] == [0.0] * (recovery - 1)
    assert 5.0 in after
    assert backend.stats.link_losses >= 1


def test_fake_runs_from_the_command_line():
    with make_backend(timeout=15.0) as backend:
        process = subprocess.Popen(
            [sys.executable, "-m", "robot.fri.fake", "--port", str(backend.address[1]), "--cycle", "0.01",
             "--cycles", "30"], stdout=subprocess.PIPE, text=True)
        # The run ends when the fake falls silent: the backend's own timeout, 15 s for the fake
        # to start (its imports take 5 s and more on a machine loaded by other jobs), then 2 s. (Stopping the backend when the fake exits raced with a main
        # thread that a loaded machine had not yet scheduled: the queued measurements were
        # never read.)
        ticks = 0
        while backend.tick():
            backend.send(PUSH)
            ticks += 1
            backend.timeout = 2.0
        output, _ = process.communicate(timeout=10)
    summary = json.loads(output)
    stats = summary["stats"]
    assert stats["cycles"] == stats["sent"] == 30 and stats["foreign"] == 0
    assert ticks + backend.stats.skipped == 30  # a loaded machine may queue two and answer the newer
    # All 30 are answered on time on an idle machine; a loaded one may answer a few after the cycle.
    assert stats["on_time"] >= 15 and summary["round_trip_ms"]["n"] == stats["on_time"]


class RecordingPlant:
    """Wraps a plant and keeps every reading the fake took, to compare with what the client read."""

    def __init__(self, plant: Backend) -> None:
        self.plant = plant
        self.control_period = plant.control_period
        self.readings = []

    def tick(self) -> bool:
        return self.plant.tick()

    def read(self):
        self.readings.append(self.plant.read())
        return self.readings[-1]

    def send(self, wrench) -> None:
        self.plant.send(wrench)

    def close(self) -> None:
        self.plant.close()


def test_simulated_valley_reaches_the_client_through_fri():
    from robot.sim.backend import Valley  # imported here: only this test depends on the simulator

    plant = RecordingPlant(Valley(time_limit=10.0))
    with make_backend(recovery_cycles=3) as backend:
        fake = FakeController(plant, backend.address, cycle=plant.control_period, max_cycles=40)
        readings = []
        drive(backend, fake, wrench=np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0]),
              on_tick=lambda _: readings.append((backend.measurement.timestamp, backend.read())))
    assert len(readings) >= 30
    for timestamp, reading in readings:
        truth = plant.readings[round(timestamp / plant.control_period)]  # the fake stamps cycle k with k * period
        # float32 on the wire: relative rounding 6e-8 of values below ~1 m and ~100 N.
        np.testing.assert_allclose(reading.position, truth.position, atol=1e-7)
        np.testing.assert_allclose(reading.orientation, truth.orientation, atol=1e-6)
        np.testing.assert_allclose(reading.wrench, truth.wrench, rtol=1e-6, atol=1e-5)
    assert plant.readings[-1].position[2] < plant.readings[0].position[2]  # pushed down into the valley
