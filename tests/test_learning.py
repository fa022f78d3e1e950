"""Learning v_d, speed and compliant axes from simulated demonstrations with known plans."""

import math

import numpy as np
import pytest

from robot.learning import desired_direction, learn_primitives, phase_order, sector_distance
from robot.sim import simulate_demonstrations

X, Y, Z = np.eye(3)


def angle(a, b):
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.fixture(scope="module")
def valley():
    demos = simulate_demonstrations("valley", 2, 0)  # one from the left, one from the right
    return demos, learn_primitives(None, demos, labels=[demo.phase for demo in demos])


@pytest.fixture(scope="module")
def corner():
    demos = simulate_demonstrations("corner", 2, 0)
    return demos, learn_primitives(None, demos, labels=[demo.phase for demo in demos])


def test_sector_distance_matches_geometry():
    # Arc from +x to +y (in the xy plane): +z is 90 degrees off it, the bisector on it,
    # and -x is 90 degrees from the nearer end (+y).
    start, end = X[None], Y[None]
    directions = np.array([Z, (X + Y) / math.sqrt(2), -X, (X + Z) / math.sqrt(2)])
    distance = np.degrees(sector_distance(directions, start, end)[:, 0])
    np.testing.assert_allclose(distance, [90.0, 0.0, 90.0, 45.0], atol=1e-9)


def test_desired_direction_is_the_intersection_of_two_sliding_sectors():
    # Sliding down two 45-degree plates (mu = 0.3) towards each other: the environment force is
    # the normal minus friction, n - mu v. Each sector runs from v (45 degrees off -z) to -f
    # (28.3 degrees off -z on the other side); they overlap in the 56.6 degrees around -z.
    slide_right = np.array([1.0, 0.0, -1.0]) / math.sqrt(2)
    slide_left = np.array([-1.0, 0.0, -1.0]) / math.sqrt(2)
    force_right = np.array([1.0, 0.0, 1.0]) / math.sqrt(2) - 0.3 * slide_right
    force_left = np.array([-1.0, 0.0, 1.0]) / math.sqrt(2) - 0.3 * slide_left
    velocity = np.vstack([np.tile(slide_right, (20, 1)), np.tile(slide_left, (20, 1))]) * 0.1
    force = np.vstack([np.tile(force_right, (20, 1)), np.tile(force_left, (20, 1))]) * 10
    fit = desired_direction(velocity, force, np.repeat([0, 1], 20))
    assert fit.score == pytest.approx(2.0)  # every sample of both demonstrations agrees
    # The tie inside the overlap goes to the mean velocity, -z; the refined grid is ~0.5 degrees apart.
    assert angle(fit.direction, -Z) < 1.0


def test_valley_directions_follow_the_plan(valley):
    _, (free, plate, bottom) = valley
    # Free: straight down onto the plate. The two sides' free paths lean 6 and 10 degrees
    # towards their plates and do not share a 5-degree sector, so v_d is within 5 degrees
    # of one of them: within 10 degrees of -z.
    assert angle(free.direction, -Z) < 10.0
    # Plate: the sectors of the two plates meet only around -z (pushing down slides the
    # tool down either 45-degree plate, mu = 0.3); the demonstrator drifts 0.5-2 cm along
    # +y meanwhile, a few degrees.
    assert angle(plate.direction, -Z) < 6.0
    # Bottom: along the groove; its sectors all contain +y, the grazing edge.
    assert angle(bottom.direction, Y) < 2.0
    for primitive in (free, plate, bottom):
        assert 0.03 < primitive.speed < 0.3  # m/s: the demonstrator's segments are 5-25 cm in about a second


def test_valley_compliant_axes(valley):
    _, (free, plate, bottom) = valley
    # On the plate the tool slides sideways (x) although v_d is down: that axis is compliant.
    assert plate.compliant_axes.shape == (1, 3)
    assert abs(plate.compliant_axes[0] @ X) > 0.99
    assert free.compliant_axes.shape == (0, 3)
    assert bottom.compliant_axes.shape == (0, 3)


def test_corner_directions_and_stiffness(corner):
    _, (free, table, wall, push) = corner
    assert angle(free.direction, -Z) < 3.0
    assert angle(table.direction, X) < 5.0  # +x with the demonstrator's small y drift
    assert angle(wall.direction, Y) < 2.0
    assert push.info["static"] and push.speed == 0.0
    for primitive in (free, table, wall, push):
        assert primitive.compliant_axes.shape == (0, 3)


def test_phase_order_ignores_stray_labels():
    labels = [np.array([0] * 10 + [2] + [1] * 10 + [2] * 10), np.array([0] * 8 + [1] * 12 + [2] * 12)]
    order, times = phase_order(labels, 4)
    assert order == [0, 1, 2, 3] and math.isinf(times[3])


def test_learning_checks_its_input(valley):
    demos, _ = valley
    with pytest.raises(ValueError, match="labels"):
        learn_primitives(None, demos, labels=[demos[0].phase])
    with pytest.raises(ValueError, match=r"labels\[0\]"):
        learn_primitives(None, demos, labels=[demos[0].phase[:5], demos[1].phase])
    with pytest.raises(ValueError, match="model or labels"):
        learn_primitives(None, demos)


def test_hose_engaged_phase_twists_about_z_and_presses():
    demos = simulate_demonstrations("hose", 2, 0)
    free, engaged = learn_primitives(None, demos, labels=[demo.phase for demo in demos])
    assert free.rotational and free.angular_speed == 0.0  # the approach does not turn
    assert angle(free.direction, -Z) < 10.0
    # Engaged: the tool stays on the coupler (static translation) and turns about +z at
    # about the demonstrator's 95-100 degrees in 2 s (~0.8 rad/s; faster mid-turn).
    assert engaged.speed == 0.0
    assert angle(engaged.angular_direction, Z) < 3.0
    assert 0.4 < engaged.angular_speed < 2.0
    # It keeps pressing onto the coupler as the demonstrator did (press depth x hand stiffness ~ 8 N).
    assert engaged.preload[2] < -3.0
