"""The impedance law F = K (x* - x), its setpoint, smooth switching and serialisation."""

import json
import math

import numpy as np
import pytest

from robot.primitives import (
    ImpedancePrimitive,
    PrimitiveExecutor,
    compliant_stiffness,
    primitives_from_dict,
    primitives_to_dict,
)

X, Y, Z = np.eye(3)


def test_law_is_a_spring_with_zero_stiffness_on_compliant_axes():
    primitive = ImpedancePrimitive(direction=-Z, speed=0.1, stiffness=800.0, compliant_axes=[X])
    state, setpoint = np.array([0.1, 0.2, 0.3]), np.array([0.13, 0.21, 0.28])
    wrench = primitive.forward(state, setpoint)
    # K = 800 (I - x x^T): nothing along x, 800 N/m along y and z, no torque.
    np.testing.assert_allclose(wrench, [0.0, 800 * 0.01, 800 * -0.02, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(primitive.gain[:3, :3], np.diag([0.0, 800.0, 800.0]), atol=1e-12)


def test_stiffness_matrix_is_symmetric_and_full_for_oblique_axes():
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    stiffness = compliant_stiffness(500.0, axis[None])
    np.testing.assert_allclose(stiffness, stiffness.T, atol=0)
    np.testing.assert_allclose(stiffness @ axis, 0.0, atol=1e-12)
    assert stiffness[0, 1] != 0.0  # not diagonal in the base frame
    np.testing.assert_allclose(stiffness @ Z, 500.0 * Z, atol=1e-12)


def test_setpoint_advances_along_the_direction_at_the_speed():
    primitive = ImpedancePrimitive(direction=Y, speed=0.05, stiffness=100.0)
    setpoint = np.zeros(3)
    for _ in range(100):
        setpoint = primitive.advance(setpoint, 0.01)
    # 100 steps of 0.05 m/s * 10 ms; summing 100 equal floats costs ~1e-16 each.
    np.testing.assert_allclose(setpoint, [0.0, 0.05, 0.0], atol=1e-14)


def test_rotational_primitive_twists_its_setpoint_and_commands_a_torque():
    primitive = ImpedancePrimitive(
        direction=np.zeros(3), speed=0.0, stiffness=500.0, angular_direction=Z, angular_speed=0.8,
        rotational_stiffness=5.0, rotational=True,
    )
    state = np.zeros(6)
    setpoint = primitive.advance(state, 0.01)
    np.testing.assert_allclose(setpoint, [0, 0, 0, 0, 0, 0.008], atol=1e-15)
    np.testing.assert_allclose(primitive.forward(state, setpoint), [0, 0, 0, 0, 0, 5.0 * 0.008], atol=1e-15)


def test_switch_keeps_gains_and_setpoint_continuous_then_decays_to_the_new_primitive():
    free = ImpedancePrimitive(direction=-Z, speed=0.1, stiffness=800.0)
    slide = ImpedancePrimitive(direction=X, speed=0.1, stiffness=400.0, compliant_axes=[Y])
    dt, tau = 0.01, 0.05
    executor = PrimitiveExecutor([free, slide], time_constant=tau, max_lead=math.inf)
    state = np.zeros(3)
    executor.switch(0, state)
    for _ in range(10):
        executor.step(state, dt)
    before_gain, before_setpoint = executor.gain, executor.setpoint
    executor.switch(1, state)
    # No jump at the switch: the commanded gains and setpoint are those of a moment ago.
    np.testing.assert_allclose(executor.gain, before_gain, atol=1e-12)
    np.testing.assert_allclose(executor.setpoint, before_setpoint, atol=1e-12)
    gap = before_gain - slide.gain
    for _ in range(5):
        executor.step(state, dt)
    # The offset decays by exp(-dt / tau) per tick, exactly.
    np.testing.assert_allclose(executor.gain - slide.gain, gap * math.exp(-5 * dt / tau), atol=1e-12)
    offset = executor.setpoint - 5 * dt * 0.1 * X
    np.testing.assert_allclose(offset, before_setpoint * math.exp(-5 * dt / tau), atol=1e-12)


def test_setpoint_lead_is_capped_when_the_tool_is_blocked():
    primitive = ImpedancePrimitive(direction=-Z, speed=0.1, stiffness=800.0)
    executor = PrimitiveExecutor([primitive], time_constant=0.0, max_lead=0.03)
    blocked = np.zeros(3)
    executor.switch(0, blocked)
    for _ in range(200):
        command = executor.step(blocked, 0.01)
    # 2 s at 0.1 m/s would put the setpoint 20 cm deep; the cap holds it 3 cm ahead.
    np.testing.assert_allclose(command[:3], [0.0, 0.0, -800 * 0.03], atol=1e-9)


def test_dict_round_trip_is_json():
    primitives = [
        ImpedancePrimitive(direction=-Z, speed=0.1, stiffness=800.0, compliant_axes=[X], phase=0, info={"bic": [1.0, 2.0]}),
        ImpedancePrimitive(direction=Y, speed=0.15, stiffness=800.0, phase=1),
    ]
    text = json.dumps(primitives_to_dict(primitives), allow_nan=False)
    again = primitives_from_dict(json.loads(text))
    for original, loaded in zip(primitives, again):
        state, setpoint = np.array([0.0, 0.1, 0.2]), np.array([0.01, 0.0, 0.1])
        np.testing.assert_array_equal(original.forward(state, setpoint), loaded.forward(state, setpoint))
        np.testing.assert_array_equal(original.velocity, loaded.velocity)
        assert loaded.phase == original.phase and loaded.info == original.info


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(direction=[0.0, 0.0, 2.0], speed=0.1, stiffness=1.0), "unit vector"),
        (dict(direction=Z, speed=-0.1, stiffness=1.0), "speed"),
        (dict(direction=Z, speed=0.1, stiffness=math.nan), "stiffness"),
        (dict(direction=Z, speed=0.1, stiffness=1.0, compliant_axes=[[1.0, 1.0, 0.0]]), "orthonormal"),
    ],
    ids=str,
)
def test_bad_primitives_raise(options, message):
    with pytest.raises(ValueError, match=message):
        ImpedancePrimitive(**options)


def test_bad_dicts_raise():
    with pytest.raises(ValueError, match="format"):
        primitives_from_dict({"primitives": []})
    with pytest.raises(ValueError, match="missing"):
        primitives_from_dict({"format": "phasemodels-impedance-primitives", "version": 1, "primitives": [{"speed": 1.0}]})
