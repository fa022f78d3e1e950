"""Scenes, demonstrator and backend of the simulator: labels, success, files, the Backend interface."""

import math

import numpy as np
import pandas as pd
import pytest

from phasemodels.orientation import chart_to_quaternions
from robot.backend import Backend, RobotReading
from robot.sim import (
    Corner,
    DemonstratorOptions,
    Hose,
    SensorModel,
    Valley,
    make_scene,
    simulate_demonstration_sets,
    simulate_demonstrations,
    write_demonstrations,
)
from robot.sim.demonstrator import plan_demonstration

TASKS = ("valley", "corner", "hose")
# A person takes about a second per phase; 0.3 s is the shortest plausible one.
MIN_PHASE_SECONDS = 0.3


@pytest.fixture(scope="module")
def demos():
    return {task: simulate_demonstrations(task, 4, seed=7) for task in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_labels_follow_the_scene_order_and_each_phase_lasts(task, demos):
    scene = make_scene(task)
    for demo in demos[task]:
        phase = demo.phase
        assert np.all(np.diff(phase) >= 0), f"{demo.name}: phases go backwards"
        assert phase[0] == 0 and phase[-1] == scene.num_phases - 1
        durations = np.bincount(phase, minlength=scene.num_phases) * demo.sample_period
        assert durations.min() >= MIN_PHASE_SECONDS, f"{demo.name}: phase durations {durations}"
        assert 2.5 <= demo.time[-1] <= 8.0


@pytest.mark.parametrize("task", TASKS)
def test_demonstrations_end_in_success(task, demos):
    scene = make_scene(task)
    for demo in demos[task]:
        final = demo.state[-1]
        orientation = None
        if scene.rotational:
            orientation = chart_to_quaternions(final[None, 3:], demo.orientation_reference)[0]
        assert bool(scene.success(final[:3], orientation)), demo.name


def test_demonstration_layout(demos):
    valley, hose = demos["valley"][0], demos["hose"][0]
    assert valley.state_names == ("x", "y", "z") and valley.wrench_names == ("fx", "fy", "fz")
    assert valley.orientation_reference is None
    np.testing.assert_allclose(valley.time, np.arange(valley.num_samples) * 0.01, rtol=0, atol=1e-12)
    assert hose.state_names == ("x", "y", "z", "rx", "ry", "rz")
    assert hose.wrench_names == ("fx", "fy", "fz", "tx", "ty", "tz")
    np.testing.assert_allclose(hose.orientation_reference, [0, 0, 0, 1], atol=1e-12)
    # The coupler's stop ends the quarter turn at 90 degrees (the hand presses a few
    # degrees further against the stop's 50 N m/rad).
    assert math.degrees(hose.state[-1, 5]) == pytest.approx(90.0, abs=3.0)
    # The resisting torque opposes the turn while it turns.
    turning = np.gradient(hose.state[:, 5], hose.time) > 0.3
    assert np.mean(hose.wrench[turning, 5]) < -0.2


def test_valley_demonstrations_alternate_sides(demos):
    sides = [demo.state[0, 0] for demo in demos["valley"]]
    assert sides[0] < 0 < sides[1] and sides[2] < 0 < sides[3]
    pair = simulate_demonstrations("valley", 2, seed=3, speed=2.0)
    assert pair[0].state[0, 0] < 0 < pair[1].state[0, 0]
    assert pair[0].name.endswith("left") and pair[1].name.endswith("right")


def test_plate_force_is_along_the_normal_and_friction_opposes_sliding(demos):
    scene = make_scene("valley")
    for demo in demos["valley"]:
        sliding = demo.phase == 1
        velocity = np.gradient(demo.state, demo.time, axis=0)[sliding]
        force = demo.wrench[sliding]
        normal = scene.plate_set().normal[0 if demo.state[0, 0] < 0 else 1].numpy()
        moving = np.linalg.norm(velocity, axis=1) > 0.02
        normal_part = force[moving] @ normal
        tangential = force[moving] - normal_part[:, None] * normal
        assert np.all(normal_part > 0)  # the plate pushes the tool out
        direction = velocity[moving] / np.linalg.norm(velocity[moving], axis=1, keepdims=True)
        # Friction points against the sliding: mean cosine near -1 (noise 0.1 N on ~2 N).
        cosine = np.sum(tangential * direction, axis=1) / np.linalg.norm(tangential, axis=1)
        assert np.mean(cosine) < -0.95
        # Sliding friction sits on the cone: |f_t| = 0.3 f_n up to the sensor noise.
        ratio = np.linalg.norm(tangential, axis=1).mean() / normal_part.mean()
        assert ratio == pytest.approx(0.3, abs=0.03)


def test_same_seed_gives_the_same_files_bit_for_bit(tmp_path):
    # Twice the demonstrator's speed: shorter runs, same code paths.
    first = write_demonstrations("hose", 1, 11, tmp_path / "a", speed=2.0)
    second = write_demonstrations("hose", 1, 11, tmp_path / "b", speed=2.0)
    other = write_demonstrations("hose", 1, 12, tmp_path / "c", speed=2.0)
    assert [p.name for p in first] == ["hose_000.csv"]
    assert first[0].read_bytes() == second[0].read_bytes()
    assert first[0].read_bytes() != other[0].read_bytes()
    columns = list(pd.read_csv(first[0], nrows=1).columns)
    assert columns == ["time", "x", "y", "z", "qx", "qy", "qz", "qw", "fx", "fy", "fz", "tx", "ty", "tz", "phase"]


def test_a_demonstration_does_not_depend_on_its_batch():
    alone = simulate_demonstrations("corner", 1, 5, speed=2.0)[0]
    batched = simulate_demonstrations("corner", 2, 5, speed=2.0)[0]
    assert np.array_equal(alone.state, batched.state) and np.array_equal(alone.wrench, batched.wrench)
    assert np.array_equal(alone.phase, batched.phase)


def test_demonstration_sets_are_the_separate_calls_bit_for_bit():
    sets = simulate_demonstration_sets("hose", [(1, 5), (2, 6)], speed=2.0)
    for together, (num_demos, seed) in zip(sets, [(1, 5), (2, 6)]):
        for a, b in zip(together, simulate_demonstrations("hose", num_demos, seed, speed=2.0), strict=True):
            assert a.name == b.name and np.array_equal(a.time, b.time) and np.array_equal(a.state, b.state)
            assert np.array_equal(a.wrench, b.wrench) and np.array_equal(a.phase, b.phase)
            assert np.array_equal(a.orientation_reference, b.orientation_reference)


def test_bad_arguments_raise_value_errors():
    with pytest.raises(ValueError, match="task"):
        simulate_demonstrations("peg", 1, 0)
    with pytest.raises(ValueError, match="unknown demonstrator option"):
        simulate_demonstrations("valley", 1, 0, stifness=3.0)
    with pytest.raises(ValueError, match="side"):
        simulate_demonstrations("valley", 1, 0, sides=["up"])
    with pytest.raises(ValueError, match="num_demos"):
        simulate_demonstrations("valley", 0, 0)
    with pytest.raises(ValueError, match="wrench"):
        Valley().send(np.zeros(3))


def drive_with_ground_truth(backend, commands):
    """Push with a fixed wrench per ground-truth phase until success or the time limit."""
    while backend.tick():
        reading = backend.read()
        backend.send(commands[reading.phase])
        if backend.success():
            break
    return backend.success()


@pytest.mark.parametrize(
    "side, offsets",
    [("left", ([0.02, 0, 0], [0, -0.02, 0])), ("right", ([-0.02, 0, 0], [0, 0.0141, 0.0141]))],
)
def test_valley_backend_succeeds_from_starts_near_the_default(side, offsets):
    down, along = np.array([0, 0, -8.0, 0, 0, 0]), np.array([0, 6.0, -8.0, 0, 0, 0])
    start = Valley.default_start(side)
    options = DemonstratorOptions(start_spread=0.0)
    nominal = plan_demonstration(make_scene("valley"), side, np.random.default_rng(0), options).waypoints[0]
    np.testing.assert_array_equal(start, nominal)  # the demonstrator's nominal start
    for offset in offsets:  # 2 cm towards the bottom line, back, up and forward
        run = Valley(start + offset, seed=1, time_limit=6.0)
        assert drive_with_ground_truth(run, {0: down, 1: down, 2: along}), offset


def test_corner_and_hose_backends_succeed_with_a_phase_controller():
    corner = Corner(time_limit=6.0)
    push = {0: [0, 0, -8.0, 0, 0, 0], 1: [6.0, 0, -8.0, 0, 0, 0], 2: [6.0, 6.0, -8.0, 0, 0, 0]}
    push[3] = push[2]
    assert drive_with_ground_truth(corner, {k: np.array(v) for k, v in push.items()})
    hose = Hose(time_limit=6.0)
    assert drive_with_ground_truth(hose, {0: np.array([0, 0, -8.0, 0, 0, 0]), 1: np.array([0, 0, -8.0, 0, 0, 1.0])})


def test_backend_interface_time_limit_and_close():
    run = Valley(side="right", time_limit=0.05, control_period=0.01)
    assert isinstance(run, Backend) and run.control_period == 0.01
    first = run.read()
    assert isinstance(first, RobotReading) and first.phase == 0 and first.time == 0.0
    # The reading carries the pose noise of the sensor model: within 5 standard deviations.
    np.testing.assert_allclose(first.position, Valley.default_start("right"), rtol=0, atol=5 * run.sensor.position_noise)
    ticks = 0
    while run.tick():
        ticks += 1
    assert ticks == 5 and run.read().time == pytest.approx(0.05)
    other = Hose()
    other.close()
    assert not other.tick()
    assert run.scene.bottom_end[1] == pytest.approx(0.3)


def test_sensor_model_noise_bias_and_spikes():
    rng = np.random.default_rng(0)
    exact = np.zeros((20000, 6))
    assert np.array_equal(SensorModel(force_noise=0.0, torque_noise=0.0).measure(exact, rng), exact)
    noisy = SensorModel(force_noise=0.1, torque_noise=0.003, bias=(1.0, 0, 0, 0, 0, 0)).measure(exact, rng)
    # 20000 samples: the std estimate is within 3 % (six standard errors of 0.5 %).
    np.testing.assert_allclose(noisy.std(0), [0.1] * 3 + [0.003] * 3, rtol=0.03)
    assert noisy[:, 0].mean() == pytest.approx(1.0, abs=0.01)
    spiky = SensorModel(force_noise=0.0, torque_noise=0.0, spike_probability=0.01).measure(exact, rng)
    assert 0.005 < np.mean(np.abs(spiky[:, :3]) > 1.0) < 0.015
    with pytest.raises(ValueError, match="spike_probability"):
        SensorModel(spike_probability=2.0)


def test_plot_demonstration_writes_a_figure(demos, tmp_path):
    import matplotlib.pyplot as plt

    from robot.sim.plots import plot_demonstration

    figure = plot_demonstration(demos["hose"][0])
    path = tmp_path / "hose.png"
    figure.savefig(path)
    plt.close(figure)
    assert len(figure.axes) == 2 and path.stat().st_size > 10_000


def test_hose_coupler_locks_the_position_and_resists_the_twist():
    run = Hose(sensor_noise=0.0, time_limit=1.6)
    scene = run.scene
    lateral_push, twist_torque = 2.0, 1.0
    spins, torques, offsets = [], [], []
    engaged_at = None
    while run.tick():
        reading = run.read()
        engaged = reading.phase == 1
        run.send(np.array([lateral_push, 0.0, -8.0, 0.0, 0.0, twist_torque if engaged else 0.0]))
        if engaged and engaged_at is None:
            engaged_at = reading.time
        if engaged and reading.time > engaged_at + 0.3:  # 12 time constants I / (D_r + c_r)
            spins.append(run.simulator.state.angular_velocity[0, 2].item())
            torques.append(reading.wrench[5])
            offsets.append(reading.position[0])
    assert engaged_at is not None and len(spins) > 50
    # Steady turning: torque = (D_r + c) w + Coulomb (tanh saturated at w >> 0.05 rad/s).
    damping = scene.robot_parameters().rotational_damping + scene.twist_damping
    expected = (twist_torque - scene.twist_friction) / damping
    np.testing.assert_allclose(spins, expected, rtol=1e-3)
    # The sensor reads the coupler's resisting torque.
    np.testing.assert_allclose(torques, -(scene.twist_damping * expected + scene.twist_friction), rtol=1e-3)
    # The lock spring holds the side push plus at most the face's static friction
    # (mu 8 N), which may keep some of the landing offset: (2 + 2.4) N / 3000 N/m.
    assert max(abs(x) for x in offsets) <= (lateral_push + scene.friction * 8.0) / scene.lock_stiffness
    assert run.read().phase == 1 and not run.success()  # not yet turned 85 degrees
