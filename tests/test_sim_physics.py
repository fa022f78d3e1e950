"""Physics of the torch simulator: penetration, friction cone, stick/slip, energy, sensor, batching."""

import math

import numpy as np
import pytest
import torch

from robot.sim import ContactParameters, Plate, PlateSet, RobotParameters, Simulator, Valley
from robot.sim.physics import orientation_error
from robot.sim.rotations import (
    quaternion_from_rotation_vector,
    quaternion_multiply,
    rotation_vector_from_quaternion,
    twist_angle_z,
)
from robot.sim.scenes import ValleyScene

DTYPE = torch.float64
CONTACT = ContactParameters()
ROBOT = RobotParameters()


def floor(offset=0.01, friction=0.3):
    return PlateSet([Plate("floor", (0, 0, 0), (0, 0, 1), (1, 0, 0), offset=offset, friction=friction)], DTYPE, None)


def incline(angle_degrees, friction=0.3):
    """A plate tilted about y: it descends towards +x."""
    angle = math.radians(angle_degrees)
    normal = (math.sin(angle), 0.0, math.cos(angle))
    down_slope = (math.cos(angle), 0.0, -math.sin(angle))
    plates = PlateSet([Plate("incline", (0, 0, 0), normal, down_slope, offset=0.0, friction=friction)], DTYPE, None)
    return plates, torch.tensor(normal, dtype=DTYPE), torch.tensor(down_slope, dtype=DTYPE)


def wrench(force, torque=(0.0, 0.0, 0.0)):
    return torch.tensor([*force, *torque], dtype=DTYPE)


def test_penetration_stays_below_the_energy_bound_and_settles_at_force_over_stiffness():
    force, height = 20.0, 0.05
    plates = floor(offset=0.01)
    sim = Simulator(plates, torch.tensor([[0.0, 0.0, 0.01 + height]], dtype=DTYPE))
    depths = []
    for _ in range(2000):
        depths.append(sim.step(wrench((0.0, 0.0, -force))).penetration[0, 0].item())
    # Energy balance of the drop without any dissipation: 1/2 k d^2 <= F (h + d).
    bound = (force + math.sqrt(force**2 + 2 * CONTACT.stiffness * force * height)) / CONTACT.stiffness
    assert max(depths) < bound
    # At rest the spring alone carries F; 2 s is 20 decay times of the 2 kg tool on
    # the near-critically damped contact, so the residual is far below 1e-9 m.
    assert depths[-1] == pytest.approx(force / CONTACT.stiffness, abs=1e-9)


def test_friction_never_leaves_the_cone_under_random_wrenches():
    generator = torch.Generator().manual_seed(0)
    scene = ValleyScene()
    batch = 16
    start = torch.tensor(scene.default_start("left"), dtype=DTYPE).repeat(batch, 1)
    start[:, 0] += 0.05  # just above the left plate, 1.2 cm from the bottom line
    start[:, 2] = 0.01 + scene.groove_height
    sim = Simulator(scene.plate_set(), start, robot=scene.robot_parameters())
    worst = 0.0
    slips = sticks = 0
    for step in range(1500):
        if step % 50 == 0:  # a new random push every 50 ms: many stick/slip transitions
            command = torch.randn(batch, 6, generator=generator, dtype=DTYPE) * torch.tensor(
                [6.0, 6.0, 6.0, 0.05, 0.05, 0.05], dtype=DTYPE
            )
            command[:, 2] -= 8.0
        contact = sim.step(command)
        friction = torch.linalg.vector_norm(contact.friction, dim=-1)
        limit = 0.3 * contact.normal_force
        # The slip branch scales onto the cone: equality up to a few ulps of |f|.
        worst = max(worst, (friction - limit * (1 + 1e-12) - 1e-15).max().item())
        touching = contact.touching
        slips += int(((friction >= limit * (1 - 1e-12)) & touching & (limit > 0)).sum())
        sticks += int(((friction < limit * (1 - 1e-9)) & touching).sum())
    assert worst <= 0.0
    assert slips > 1000 and sticks > 1000  # both regimes were exercised


@pytest.mark.parametrize("margin_degrees", [5.0])
def test_a_block_slides_on_a_steep_incline_and_stays_on_a_shallow_one(margin_degrees):
    mu, force = 0.3, 10.0
    critical = math.degrees(math.atan(mu))
    for angle, should_slide in ((critical + margin_degrees, True), (critical - margin_degrees, False)):
        plates, normal, down = incline(angle, mu)
        sim = Simulator(plates, torch.zeros(1, 3, dtype=DTYPE))
        push = wrench((0.0, 0.0, -force))
        positions = []
        for _ in range(1500):
            sim.step(push)
            positions.append(sim.state.position[0].clone())
        travel = torch.stack(positions) @ down
        theta = math.radians(angle)
        if should_slide:
            # Steady sliding: D v = F (sin - mu cos); 1.5 s is 15 time constants m/D.
            expected = force * (math.sin(theta) - mu * math.cos(theta)) / ROBOT.damping
            speed = (travel[-1] - travel[-101]).item() / 0.1
            assert speed == pytest.approx(expected, rel=1e-6)
        else:
            # Sticking never lets the friction spring stretch beyond the cone, mu f_n / k_t.
            creep_bound = mu * force * math.cos(theta) / CONTACT.tangential_stiffness
            assert travel.abs().max().item() <= creep_bound
            # ... and once the transient has died out, nothing moves (1 nm over the last second).
            assert (travel[-1] - travel[500]).abs().item() < 1e-9


def test_energy_of_a_dropped_tool_never_increases():
    plates = floor(offset=0.01, friction=0.3)
    # Drop from 4 cm with a push that also drives it sideways: impact, bounce, slip, roll.
    sim = Simulator(plates, torch.tensor([[0.0, 0.0, 0.05]], dtype=DTYPE))
    push = wrench((3.0, 1.0, -10.0))

    def energy():
        state = sim.state
        gap, _ = plates.gap(state.position)
        depth = torch.clamp(-gap, min=0.0)
        kinetic = 0.5 * ROBOT.mass * state.velocity.square().sum() + 0.5 * ROBOT.inertia * state.angular_velocity.square().sum()
        potential = -(push[:3] * state.position).sum()
        springs = 0.5 * CONTACT.stiffness * depth.square().sum() + 0.5 * CONTACT.tangential_stiffness * state.stretch.square().sum()
        return (kinetic + potential + springs).item()

    energies = [energy()]
    for _ in range(1500):
        sim.step(push)
        energies.append(energy())
    increases = np.diff(energies)
    # Energies are O(1 J) sums of a few float64 terms: round-off is ~1e-15 J, bound 1e-12 J.
    assert increases.max() <= 1e-12
    assert energies[-1] < energies[0] - 0.3  # the drop dissipated most of F h = 0.4 J


def test_sensor_wrench_balances_the_command_in_static_contact():
    scene = ValleyScene()
    start = scene.bottom_end - (0.0, 0.15, 0.0)
    run = Valley(start, sensor_noise=0.0, time_limit=2.0)
    command = np.array([0.5, 2.0, -10.0, 0.01, -0.02, 0.03])  # friction holds 2 N < 0.3 * 14 N
    run.send(command)
    while run.tick():
        pass
    reading = run.read()
    state = run.simulator.state
    assert reading.phase == 2
    assert np.linalg.norm(state.velocity.numpy()) < 1e-9  # at rest after 2 s (20 time constants)
    np.testing.assert_allclose(reading.wrench[:3], -command[:3], atol=1e-6)
    # Torques: contact + command + the robot's holding torque sum to zero.
    holding = -np.asarray(scene.robot_parameters().rotational_stiffness) * orientation_error(
        state.orientation, run.simulator.hold_orientation
    )[0].numpy()
    np.testing.assert_allclose(reading.wrench[3:], -(command[3:] + holding), atol=1e-6)


def test_batched_step_equals_one_run_at_a_time():
    generator = torch.Generator().manual_seed(1)
    scene = ValleyScene()
    starts = torch.tensor(
        np.array([scene.default_start("left"), scene.default_start("right"), scene.bottom_end + (0.0, -0.1, 0.002),
                  scene.default_start("left") + (0.03, 0.0, -0.07)]),
        dtype=DTYPE,
    )
    commands = torch.randn(600, 4, 6, generator=generator, dtype=DTYPE) * 4.0
    commands[..., 2] -= 8.0
    commands[..., 3:] *= 0.01

    def run(indices):
        sim = Simulator(scene.plate_set(), starts[indices], robot=scene.robot_parameters())
        for command in commands[:, indices]:
            sim.step(command)
        return torch.cat([sim.state.position, sim.state.velocity, sim.state.orientation], dim=-1)

    together = run([0, 1, 2, 3])
    for index in range(4):
        # Only elementwise operations: a run does not see its batch (1e-12 allows for
        # vectorised kernels that round differently by batch size).
        torch.testing.assert_close(run([index]), together[index : index + 1], rtol=0, atol=1e-12)


def test_rotation_helpers_round_trip_and_twist():
    generator = torch.Generator().manual_seed(2)
    vectors = torch.randn(50, 3, generator=generator, dtype=DTYPE)
    vectors = vectors / vectors.norm(dim=-1, keepdim=True) * torch.rand(50, 1, generator=generator, dtype=DTYPE) * 3.0
    quaternions = quaternion_from_rotation_vector(vectors)
    torch.testing.assert_close(rotation_vector_from_quaternion(quaternions), vectors, rtol=0, atol=1e-12)
    turn = quaternion_from_rotation_vector(torch.tensor([[0.0, 0.0, 1.2]], dtype=DTYPE))
    assert twist_angle_z(turn).item() == pytest.approx(1.2, abs=1e-14)
    tilt = quaternion_from_rotation_vector(torch.tensor([[0.0, 0.0, 0.0]], dtype=DTYPE))
    torch.testing.assert_close(quaternion_multiply(turn, tilt), turn)
