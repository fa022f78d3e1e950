"""The valley reproduction driven over FRI (real UDP on loopback) against the fake controller."""

import socket

import numpy as np
import pytest

import inference
import phasemodels as pm
import robot
from robot.evaluation import identifiable_options
from robot.fri import FRIBackend
from robot.fri.fake import FakeController, Faults
from robot.safety import SafetyLimits
from robot.sim import Valley, simulate_demonstrations

pytestmark = pytest.mark.slow

START_OFFSET = np.array([0.01, -0.01, 0.005])  # a start the demonstrations never had


@pytest.fixture(scope="module")
def learned():
    demos = simulate_demonstrations("valley", 2, 0)
    model = pm.InputDrivenARHMM(3, **identifiable_options("valley"))
    inference.fit_em(model, demos, restarts=2, seed=0)
    return model, robot.learn_primitives(model, demos)


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize("faults", [Faults(), Faults(drop=0.05, corrupt=0.01)], ids=["clean", "5% dropped, 1% corrupted"])
def test_valley_reproduction_over_fri_reaches_the_goal_as_in_the_simulator(learned, faults):
    model, primitives = learned
    start = Valley.default_start("left") + START_OFFSET
    limits = SafetyLimits(max_time=8.0)
    direct = robot.Sequencer(model, primitives, Valley(start, seed=3), limits).run()
    assert direct.success

    plant = Valley(start, seed=3, time_limit=20.0)
    port = free_port()
    with FRIBackend(port=port, host="127.0.0.1", timeout=1.0) as backend:
        fake = FakeController(plant, ("127.0.0.1", port), cycle=plant.control_period,
                              measurement_faults=faults, command_faults=faults, seed=1)
        with fake:
            log = robot.Sequencer(model, primitives, backend, limits).run()
    assert plant.success(), log.stop_reason
    # Commands answer only intact measurements: every corrupted one was rejected.
    assert backend.stats.malformed == fake.stats.corrupted
