"""The second simulated family (robot.sim2): its physics, labels, rates, and a smoke run of its evaluation."""

import math
import time
import warnings

import numpy as np
import pytest

from experiments.generalisation import bic_choice, evaluate_family, missed_transitions
from inference import LargestPhaseCountWarning
from phasemodels.resampling import recorded_period
from robot.sim2.family import TASKS, simulate_demonstration, simulate_family
from robot.sim2.parameters import (
    HUNT_CROSSLEY,
    KELVIN_VOIGT,
    LUGRE,
    STRIBECK,
    VISCOUS,
    FrictionLaw,
    Geometry,
    Hand,
    NormalLaw,
    Plan,
    Tool,
    Tremor,
)
from robot.sim2.physics import simulate
from robot.sim2.scene import NO_COUPLER, steady_contacts

DT = 2.5e-4
TOOL = Tool(mass=1.0, damping=10.0, inertia=0.01, rotational_damping=0.1)
HAND = Hand(stiffness=800.0, damping=40.0, rotational_stiffness=2.0, rotational_damping=0.2)
RADIUS = 0.01
STEADY = Tremor(np.full((4, 3), 10.0), np.zeros((4, 3)), np.zeros(4))


def table(friction_scale: float = 1.0) -> Geometry:
    """A horizontal plane z = 0 under a sphere of RADIUS."""
    rows = lambda *values: np.array([values], dtype=np.float64)  # noqa: E731
    return Geometry(rows(0, 0, 0), rows(0, 0, 1), rows(1, 0, 0), rows(0, 1, 0), rows(-1, 1, -1, 1),
                    np.array([RADIUS]), np.zeros(3), np.array([0.0, 0.0, 1.0]), np.zeros((0, 4)), np.zeros((0, 2)),
                    np.zeros(0, dtype=bool), RADIUS, np.array([friction_scale]), 0.03)


def plan(start, *moves) -> Plan:
    """A plan of time-only ``(goal, duration)`` moves (the last one lasts for ever)."""
    goals = np.array([goal for goal, _ in moves], dtype=np.float64)
    durations = np.array([duration for _, duration in moves])
    count = len(moves)
    return Plan(np.asarray(start, dtype=np.float64), goals, np.zeros(count), durations, durations.copy(),
                np.zeros(count, dtype=np.int64), np.full(count, 0.1), np.zeros(count))


def run(normal, friction, hand_plan, seconds, geometry=None, tool=TOOL, hand=HAND):
    steps = int(round(seconds / DT))
    return simulate(tool, normal, friction, geometry or table(), NO_COUPLER, hand, hand_plan, np.zeros((steps, 3)),
                    STEADY, DT, np.arange(steps))


COULOMB = FrictionLaw(STRIBECK, static=0.5, kinetic=0.3, stribeck_speed=0.005, viscous=0.0, bristle_stiffness=1e4,
                      bristle_damping=30.0)


@pytest.mark.parametrize("law", [NormalLaw(KELVIN_VOIGT, 5e4, 200.0, 1.0), NormalLaw(HUNT_CROSSLEY, 3e6, 0.5, 1.5)])
def test_a_pressed_tool_settles_where_the_contact_balances_the_hand(law):
    target = -0.01  # the hand aims 2 cm below the contact height of the sphere's centre
    recording = run(law, COULOMB, plan((0, 0, 0.03), ((0, 0, target), 0.5)), 2.0)
    depth = recording.penetration[-1, 0]
    contact = law.stiffness * depth**law.exponent
    assert HAND.stiffness * (RADIUS - depth - target) == pytest.approx(contact, rel=1e-3)
    # The table pushes the tool up (the environment's wrench on the tool); nothing acts sideways.
    assert recording.wrench[-1, 2] == pytest.approx(contact, rel=1e-3)
    assert np.abs(recording.wrench[-1, :2]).max() < 1e-6
    assert recording.position[-1, 2] == pytest.approx(RADIUS - depth, abs=1e-9)


@pytest.mark.parametrize(
    "friction",
    [
        COULOMB,
        COULOMB._replace(law=VISCOUS, static=0.3, viscous=20.0),
        COULOMB._replace(law=LUGRE, viscous=2.0),
    ],
    ids=["stribeck", "viscous", "lugre"],
)
def test_friction_opposes_sliding_with_the_law_s_magnitude(friction):
    law = NormalLaw(KELVIN_VOIGT, 5e4, 300.0, 1.0)
    pressed = (0.0, 0.0, -0.01)
    recording = run(law, friction, plan((0, 0, 0.03), (pressed, 0.5), ((0.2, 0.0, -0.01), 2.0)), 3.0)
    velocity = np.gradient(recording.position[:, 0], DT)
    sliding = (velocity > 0.03) & (recording.penetration[:, 0] > 0)
    assert sliding.sum() > 1000
    force, normal = recording.wrench[sliding, 0], recording.wrench[sliding, 2]
    assert np.all(force < 0)  # opposes the sliding along +x
    expected = friction.kinetic * normal + friction.viscous * velocity[sliding]
    np.testing.assert_allclose(-force, expected, rtol=0.05)


@pytest.mark.parametrize("pull", [0.8, 1.2])
def test_static_friction_holds_the_tool_below_the_breakaway_force(pull):
    law = NormalLaw(KELVIN_VOIGT, 5e4, 300.0, 1.0)
    normal = HAND.stiffness * (RADIUS + 0.01)  # about, with the penetration below
    offset = pull * COULOMB.static * normal / HAND.stiffness
    recording = run(law, COULOMB, plan((0, 0, 0.03), ((0, 0, -0.01), 1.0), ((offset, 0, -0.01), 1.0)), 3.0)
    moved = recording.position[-1, 0] - recording.position[int(1.0 / DT), 0]
    if pull < 1:
        assert abs(moved) < 1e-9
        assert -recording.wrench[-1, 0] == pytest.approx(HAND.stiffness * (offset - recording.position[-1, 0]), rel=1e-6)
    else:
        assert moved > 1e-3


def test_impacts_give_a_force_spike_and_bounces_are_not_phases():
    law = NormalLaw(KELVIN_VOIGT, 1e5, 0.05 * 2 * math.sqrt(1e5), 1.0)  # lightly damped: it bounces
    soft = HAND._replace(stiffness=300.0, damping=20.0)
    recording = run(law, COULOMB, plan((0, 0, 0.05), ((0, 0, -0.03), 0.3)), 1.0, hand=soft)
    touching = recording.penetration[:, 0] > 0
    assert np.flatnonzero(np.diff(touching.astype(int)) == -1).size >= 1  # it leaves the table again
    settled = recording.wrench[-1, 2]
    assert recording.wrench[:, 2].max() > 2 * settled  # the impact's peak
    time = np.arange(len(touching)) * DT
    steady = steady_contacts(recording.flags, time)[:, 0]
    first = np.argmax(steady)
    assert steady[first:].all()  # one contact phase from the first touch on


def test_a_hand_that_creeps_onto_a_surface_keeps_pushing_through_its_reaction():
    # The first move ends 1 cm above the contact height: the hand creeps on at 2 cm/s until the
    # tool touches, and for the reaction delay after; the last move presses from wherever it was.
    law = NormalLaw(KELVIN_VOIGT, 5e4, 300.0, 1.0)
    creeping = Plan(np.array([0.0, 0.0, 0.03]), np.array([[0.0, 0.0, RADIUS + 0.01], [0.0, 0.0, 0.0]]), np.zeros(2),
                    np.array([0.3, 0.5]), np.array([10.0, 10.0]), np.array([1, 0]), np.array([0.2, 0.2]),
                    np.array([0.02, 0.0]))
    recording = run(law, COULOMB, creeping, 2.0)
    touching = recording.penetration[:, 0] > 0
    first = np.argmax(touching)
    assert 0.7 < first * DT < 1.0  # 0.3 s to arrive, then 1 cm at 2 cm/s
    assert touching[first:].all()  # the target never jumps back off the table
    assert np.all(np.diff(recording.wrench[first:, 2]) > -1.0)  # the push grows smoothly
    assert recording.wrench[-1, 2] == pytest.approx(law.stiffness * recording.penetration[-1, 0], rel=1e-3)


@pytest.mark.parametrize("task", TASKS)
def test_labels_follow_the_contact(task):
    simulated = simulate_demonstration(task, 3, 1, duration=(15.0, 15.0), rate=(200.0, 200.0), noise=False)
    demo, recording, scene = simulated.demonstration, simulated.recording, simulated.scene
    assert [int(p) for p in np.unique(demo.phase)] == list(range(scene.num_phases))
    first_entries = [np.argmax(demo.phase == phase) for phase in range(scene.num_phases)]
    assert first_entries == sorted(first_entries)
    # The label from the instantaneous contacts (and the coupler's flags) agrees almost everywhere.
    instantaneous = np.concatenate((recording.penetration > 0, recording.flags[:, recording.penetration.shape[1]:]), axis=1)
    assert np.mean(scene.label(instantaneous) == demo.phase) > 0.98
    untouched = ~instantaneous.any(axis=1)
    assert np.abs(demo.wrench[untouched]).max() < 1e-9  # an exact sensor reads nothing in free motion
    assert np.all(np.abs(demo.wrench[~untouched]).max(axis=1) > 0)
    assert np.all(np.linalg.norm(demo.wrench[demo.phase == scene.num_phases - 1, :3], axis=1) > 0.5)


def test_the_coupler_seats_briefly_then_twists_to_its_stop():
    simulated = simulate_demonstration("funnel", 0, 0, noise=False)
    demo, scene = simulated.demonstration, simulated.scene
    seat = np.flatnonzero(demo.phase == 2)
    assert 0 < demo.time[seat[-1]] - demo.time[seat[0]] < 1.0
    twist = simulated.recording.twist * scene.lugs.direction
    assert twist[demo.phase == 3].max() > scene.lugs.stop_angle
    assert np.all(twist[demo.phase < 2] < scene.lugs.free_play)


@pytest.mark.parametrize("rate", [10.0, 1000.0])
def test_the_recording_rate_is_honoured(rate):
    demo = simulate_demonstration("corner", 0, 0, duration=(16.0, 16.0), rate=(rate, rate)).demonstration
    steps = np.diff(demo.time)
    assert np.all(steps > 0)
    assert recorded_period(demo.time) == pytest.approx(1.0 / rate, rel=0.01)
    assert steps.max() <= 1.5 / rate + 2.5e-4 and steps.min() >= 0.5 / rate - 2.5e-4
    assert demo.time[-1] == pytest.approx(16.0, abs=1.5 / rate)


def test_drawn_rates_and_durations_lie_in_their_ranges_and_demonstrations_are_independent():
    demos = simulate_family("chamfer", 4, 7)
    for demo in demos:
        assert 10.0 * 0.98 <= 1.0 / recorded_period(demo.time) <= 1000.0 * 1.02
        assert 15.0 - 0.15 <= demo.time[-1] <= 40.1
    assert [d.name.rsplit("-", 1)[-1] for d in demos] == ["a", "b", "a", "b"]
    again = simulate_family("chamfer", 1, 7, start_index=2)[0]
    np.testing.assert_array_equal(again.state, demos[2].state)
    np.testing.assert_array_equal(again.wrench, demos[2].wrench)


def test_a_long_fast_demonstration_simulates_in_well_under_a_second():
    options = dict(duration=(30.0, 30.0), rate=(1000.0, 1000.0))
    simulate_demonstration("corner", 1, 0, **options)  # compiled and cached
    start = time.process_time()  # CPU time: a busy machine does not make it fail
    demo = simulate_demonstration("corner", 1, 1, **options).demonstration
    assert time.process_time() - start < 1.5
    assert demo.num_samples > 29_000


def test_missed_transitions_counts_new_phases_never_named():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert missed_transitions(truth, np.array([0, 0, 0, 1, 2, 2])) == 0
    assert missed_transitions(truth, np.array([0, 0, 0, 0, 2, 2])) == 1


def test_the_evaluation_runs_on_tiny_demonstrations():
    options = dict(restarts=1, duration=(5.0, 6.0), recorded_rate=(40.0, 40.0))
    scores = evaluate_family("chamfer", 0, {}, num_train=1, num_test=2, **options)
    assert set(scores) == {"smoothed_accuracy", "filtered_accuracy", "median_delay_ms", "no_missed_transition",
                           "plates_one_phase"}
    assert all(0.0 <= scores[key] <= 1.0 for key in scores if key != "median_delay_ms")
    assert scores["median_delay_ms"] >= 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LargestPhaseCountWarning)
        assert bic_choice("corner", 0, 1, {"preset": "paper"}, max_phases=2, restarts=1, duration=(6.0, 7.0),
                          recorded_rate=(40.0, 40.0)) in (1, 2)
