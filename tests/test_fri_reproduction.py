"""The valley reproduction over FRI (real UDP on loopback) against the fake controller.

Every run is ``phasemodels reproduce MODEL --fri PORT --fri-bind 127.0.0.1 --out run.csv``
in a subprocess, with the command's default options otherwise (the held-out check of
a real robot's setup), against a fake KRC in this process that drives the simulated
valley in real time (10 ms cycles).
"""

import gc
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pytest

import inference
import phasemodels as pm
import robot
from helpers.processes import child_environment
from phasemodels.modelfile import save_model
from robot.backend import RobotReading
from robot.commands import EXIT_STATUS, attach_primitives
from robot.fri.fake import FakeController, Faults, Replayer
from robot.primitives import primitives_from_dict
from robot.safety import SafetyLimits
from robot.sequencer import single_threaded_torch
from robot.sim import Valley, simulate_demonstrations
from robot.sim.model_options import task_options

pytestmark = pytest.mark.slow

START_OFFSET = np.array([0.01, -0.01, 0.005])  # a start the demonstrations never had
START = Valley.default_start("left") + START_OFFSET
# The fake steps the plant inside its 10 ms cycles. At the simulator's default 1 ms physics
# step a control period costs 5-8 ms of torch calls here, so on a slower or busier machine the
# fake overran most cycles and applied no command in them: what was tested was the harness,
# not the client. At 2.5 ms (stable: the contact's omega dt is 0.4) a period costs a third of
# that, and the simulator's own run still reaches the goal after ~3 s.
PHYSICS_PERIOD = 2.5e-3


def valley(time_limit: float = 20.0) -> Valley:
    """The plant of every run here: the valley from START, its sensor's noise seeded."""
    return Valley(START, seed=3, time_limit=time_limit, physics_period=PHYSICS_PERIOD)


@pytest.fixture(scope="module")
def learned():
    demos = simulate_demonstrations("valley", 2, 0)
    model = pm.InputDrivenARHMM(3, **task_options("valley"))
    inference.fit_em(model, demos, restarts=2, seed=0)
    return model, attach_primitives(model, demos)


@pytest.fixture(scope="module")
def model_file(learned, tmp_path_factory):
    model, extras = learned
    return save_model(model, tmp_path_factory.mktemp("fri") / "valley.safetensors", extras=extras)


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Tampered:
    """The valley plant, whose reading at one cycle the fake reports altered (x = 1e6 m)."""

    def __init__(self, plant, cycle: int) -> None:
        self.plant, self.cycle, self.ticks = plant, cycle, 0
        self.control_period = plant.control_period

    def tick(self) -> bool:
        self.ticks += 1
        return self.plant.tick()

    def read(self) -> RobotReading:
        reading = self.plant.read()
        if self.ticks != self.cycle:
            return reading
        return RobotReading(reading.time, np.array([1e6, *reading.position[1:]]), reading.orientation, reading.wrench)

    def send(self, wrench) -> None:
        self.plant.send(wrench)

    def close(self) -> None:
        self.plant.close()


def reproduce(model_file, out, plant, *, faults=Faults(), listeners=(), during=None, timeout=60.0):
    """Run ``phasemodels reproduce --fri`` against a fake driving ``plant``; ``during(process, fake)`` meanwhile.

    Returns ``(process, stdout, stderr, fake, ended)``: the fake is started once the command
    listens and stopped after the command has exited; ``ended`` is when the command's
    summary line (printed, flushed, once the run has ended and its log is written) arrived.
    Interpreter shutdown after it (a second with torch loaded on a busy machine) is not
    part of the run.
    """
    port = free_port()
    fake = FakeController(plant, ("127.0.0.1", port), cycle=plant.control_period, measurement_faults=faults,
                          command_faults=faults, seed=1, listeners=[listener(("127.0.0.1", port)) for listener in listeners])
    lines = []
    with subprocess.Popen(
        [sys.executable, "-m", "phasemodels.cli", "reproduce", str(model_file), "--fri", str(port),
         "--fri-bind", "127.0.0.1", "--out", str(out)],
        env=child_environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    ) as process:
        try:
            assert "listening" in process.stdout.readline()
            reader = threading.Thread(target=lambda: lines.extend((line, time.perf_counter()) for line in process.stdout))
            reader.start()
            # The fake steps the simulator's tiny tensors: one torch thread, as the sequencer does, or
            # OpenMP's second thread costs milliseconds of every 10 ms cycle on a loaded machine.
            # Late in a test session this process holds millions of objects: the collector runs
            # while the fake keeps its cycles, so that its passes over them are not the fake's pauses.
            gc.collect()
            gc.disable()
            try:
                with single_threaded_torch(), fake:
                    if during is not None:
                        during(process, fake)
                    process.wait(timeout)
            finally:
                gc.enable()
            reader.join()
            stderr = process.stderr.read()
        finally:
            process.kill()
    return process, "".join(line for line, _ in lines), stderr, fake, lines[-1][1] if lines else None


def answers(run: pd.DataFrame) -> int:
    """The commands a run sent: one per tick (row), and the final hold if the last tick's command pushed."""
    pushed = run[[column for column in run if column.startswith("commanded_")]].iloc[-1].any()
    return len(run) + int(pushed)


def wait_for(condition, timeout=20.0):
    end = time.perf_counter() + timeout
    while not condition():
        assert time.perf_counter() < end, "timed out"
        time.sleep(0.01)


@pytest.mark.parametrize("faults", [Faults(), Faults(drop=0.05, corrupt=0.01)], ids=["clean", "5% dropped, 1% corrupted"])
def test_valley_reproduction_over_fri_reaches_the_goal_with_default_options(learned, model_file, tmp_path, faults):
    model, extras = learned
    if faults == Faults():  # the start is one the simulator's own run reaches the goal from
        primitives = primitives_from_dict(extras["primitives"])
        assert robot.Sequencer(model, primitives, valley(), SafetyLimits(max_time=8.0)).run().success

    plant = valley()
    process, stdout, stderr, fake, _ = reproduce(model_file, tmp_path / "run.csv", plant, faults=faults)
    assert process.returncode == EXIT_STATUS["last phase"] == 0, stdout + stderr
    assert "last phase ended" in stdout and plant.success()
    # Commands answer only intact measurements: every corrupted one was rejected.
    assert fake.stats.foreign == 0 and all(record.answers_intact for record in fake.commands)
    run = pd.read_csv(tmp_path / "run.csv")
    if faults == Faults():
        assert 1.5 < run["time"].iloc[-1] < 8.0, fake.stats  # the simulator reaches the goal after ~3 s
        assert not fake.commands[-1].command.add_tcp_ft.any()  # the last command holds (a lossy link may drop it)
    # On the lossy link a cycle whose measurement or command is lost applies no wrench, and how
    # often the fake loses one more cycle to its own timing depends on the machine (4.6-9.2 s seen
    # here); reaching the goal within the plant's time limit (plant.success above) is the claim.


def test_a_forger_replaying_measurements_is_ignored_and_never_answered(model_file, tmp_path):
    forgers = []

    def forger(address):
        forgers.append(Replayer(address, host="127.0.0.2"))
        return forgers[0]

    plant = valley()
    process, stdout, stderr, fake, _ = reproduce(model_file, tmp_path / "run.csv", plant, listeners=[forger])
    try:
        assert process.returncode == 0, stdout + stderr
        assert plant.success() and forgers[0].sent > 100
        assert forgers[0].received() == []  # not one command went to the forger
        # Every answer went to the fake and answered one of its own measurements.
        assert fake.stats.foreign == 0 and fake.stats.commands == answers(pd.read_csv(tmp_path / "run.csv"))
    finally:
        forgers[0].close()


def test_an_implausible_pose_is_answered_by_a_hold_at_the_last_plausible_frame(model_file, tmp_path):
    plant = Tampered(valley(), cycle=60)
    process, stdout, stderr, fake, _ = reproduce(model_file, tmp_path / "run.csv", plant)
    assert process.returncode == EXIT_STATUS["safety"] == 1, stdout + stderr
    assert "workspace limit" in stdout
    bad = next(record for record in fake.measurements.values() if record.frame[0, 3] == 1e6)
    answers = [record.command for record in fake.commands if record.command.refl_seq == bad.seq]
    assert len(answers) == 1 and not answers[0].add_tcp_ft.any()
    previous = fake.measurements[bad.seq - 1].frame
    np.testing.assert_array_equal(answers[0].cart_pos, previous.astype(np.float32))
    assert all(record.command.refl_seq <= bad.seq for record in fake.commands)  # nothing after it
    run = pd.read_csv(tmp_path / "run.csv")
    assert run["x"].iloc[-1] == 1e6 and not run.iloc[-1][[c for c in run if c.startswith("commanded_")]].any()
    assert (run["x"].iloc[:-1].abs() < 1).all()


def test_silence_ends_the_run_with_its_status_within_one_and_a_half_timeouts(model_file, tmp_path):
    plant = valley()

    def fall_silent(process, fake):
        # 1 s of the task, which takes about 3 s of the plant's cycles to reach its end: silent mid-run
        # however slowly the client answers at first.
        wait_for(lambda: fake.stats.cycles >= 100)
        fake.silence(60.0)

    process, stdout, stderr, fake, ended = reproduce(model_file, tmp_path / "run.csv", plant, during=fall_silent)
    last = max(record.sent_at for record in fake.measurements.values() if record.sent_at is not None)
    assert process.returncode == EXIT_STATUS["silence"] == 3, stdout + stderr
    assert "link silent" in stdout
    assert ended - last < 1.5 * 1.0  # the default --timeout is 1 s
    assert len(pd.read_csv(tmp_path / "run.csv")) >= 50


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_signal_holds_writes_the_run_log_and_exits_with_its_status(model_file, tmp_path, name):
    plant = valley()

    def interrupt(process, fake):
        wait_for(lambda: sum(record.applied and record.command.add_tcp_ft.any() for record in list(fake.commands)) >= 30)
        process.send_signal(getattr(signal, name))

    process, stdout, stderr, fake, _ = reproduce(model_file, tmp_path / "run.csv", plant, during=interrupt)
    assert process.returncode == EXIT_STATUS[name], stdout + stderr
    # One line says so; a loaded machine may add the client's warnings of cycles it missed.
    reports = [line for line in stderr.splitlines() if line.startswith("phasemodels reproduce:")]
    assert len(reports) == 1 and f"stopped by {name}" in reports[0] and "Traceback" not in stderr
    assert not fake.commands[-1].command.add_tcp_ft.any()  # the last command holds
    run = pd.read_csv(tmp_path / "run.csv")
    assert not run.isna().any().any() and len(run) >= 30
    assert fake.stats.commands == answers(run)
