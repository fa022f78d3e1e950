"""Demonstrations of the second family: one scene per (task, seed), everything else per demonstration.

A demonstration depends only on ``(task, seed, index)`` and the options, never on
how many are simulated together: the scene comes from
``default_rng([seed, task, 0])``, and demonstration ``index`` draws its tool,
contact law, friction jitter, person, plan and duration from one child of
``SeedSequence([seed, task, 1, index])``, its hand's wander and tremor from a
second and its recorder from a third. Demonstrations alternate between the
scene's sides by index (the chamfer's plates ``a`` and ``b``).

Each demonstration lasts U(15, 40) s of recording (``duration``), starting
mid-way through the first transport and ending wherever the plan is then (often
in the middle of the last move), at a rate drawn from ``rate`` (default 10 Hz to
1 kHz, log-uniform) with jittered time stamps. The physics runs at
:data:`PHYSICS_PERIOD`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from phasemodels.demonstration import FORCE_NAMES, POSITION_NAMES, ROTATION_NAMES, TORQUE_NAMES, Demonstration
from phasemodels.orientation import quaternions_to_chart
from robot.sim2.hand import Person, draw_person, hand_signals, tilt_wobble
from robot.sim2.materials import draw_normal_law, draw_tool, jitter_friction
from robot.sim2.parameters import FrictionLaw, NormalLaw, Plan, Recording, Tool
from robot.sim2.physics import simulate
from robot.sim2.scene import Scene, steady_contacts
from robot.sim2.scenes import SCENES
from robot.sim2.sensor import Sensor, draw_sensor, draw_time_steps

__all__ = ["DURATION", "PHYSICS_PERIOD", "RATE", "TASKS", "SimulatedDemonstration", "draw_scene",
           "simulate_demonstration", "simulate_family"]

TASKS = tuple(SCENES)
PHYSICS_PERIOD = 2.5e-4
DURATION = (15.0, 40.0)
RATE = (10.0, 1000.0)
_TASK_STREAM = {task: number for number, task in enumerate(TASKS, start=1)}


class SimulatedDemonstration(NamedTuple):
    """A demonstration with everything drawn for it and its exact recording."""

    demonstration: Demonstration
    recording: Recording
    scene: Scene
    side: str
    plan: Plan
    tool: Tool
    normal: NormalLaw
    friction: FrictionLaw
    person: Person
    sensor: Sensor


def _check_task(task: str) -> None:
    if task not in SCENES:
        raise ValueError(f"task must be one of {list(TASKS)}, got {task!r}")


def draw_scene(task: str, seed: int) -> Scene:
    """The scene of ``task`` (``"chamfer"``, ``"corner"``, ``"funnel"``) for ``seed``."""
    _check_task(task)
    return SCENES[task].draw(np.random.default_rng([seed, _TASK_STREAM[task], 0]))


def simulate_demonstration(
    task: str,
    seed: int,
    index: int,
    *,
    duration: tuple[float, float] = DURATION,
    rate: tuple[float, float] = RATE,
    noise: bool = True,
    scene: Scene | None = None,
) -> SimulatedDemonstration:
    """Simulate demonstration ``index`` of ``task`` for ``seed`` (see the module docstring).

    Args:
        duration: range of the recording's length, s (uniform).
        rate: range of the sampling rate, Hz (log-uniform; equal bounds fix it).
        noise: the hand's wander and tremor, the wrist's tilt wobble and the
            recorder's bias, noise and spikes; ``False`` records the exact physics
            of a steady hand (the time stamps keep their jitter).
        scene: the scene, if already drawn (:func:`draw_scene`).
    """
    _check_task(task)
    scene = draw_scene(task, seed) if scene is None else scene
    if not 0.0 < duration[0] <= duration[1]:
        raise ValueError(f"duration must be a range 0 < low <= high in s, got {duration}")
    plan_rng, signal_rng, sensor_rng = (
        np.random.default_rng(child) for child in np.random.SeedSequence([seed, _TASK_STREAM[task], 1, index]).spawn(3)
    )
    side = scene.sides[index % len(scene.sides)]
    tool = draw_tool(plan_rng)
    normal = draw_normal_law(plan_rng, tool.mass)
    friction = jitter_friction(scene.friction, plan_rng)
    person = draw_person(plan_rng, tool)
    length = float(plan_rng.uniform(*duration))
    plan, start = scene.plan(side, person, length, plan_rng)
    steps = draw_time_steps(sensor_rng, start, length, PHYSICS_PERIOD, rate)
    wander, tremor = hand_signals(person, signal_rng, int(steps[-1]) + 1, PHYSICS_PERIOD, noise)
    recording = simulate(tool, normal, friction, scene.geometry(), scene.coupler(), person.hand, plan, wander, tremor,
                         PHYSICS_PERIOD, steps)
    sensor = draw_sensor(sensor_rng, noise)
    time = (steps - steps[0]) * PHYSICS_PERIOD
    position = sensor.measure_position(recording.position, sensor_rng)
    wrench = sensor.measure_wrench(recording.wrench, time, sensor_rng)
    name = f"{task}-seed{seed}-{index:03d}" + (f"-{side}" if len(scene.sides) > 1 else "")
    phase = scene.label(steady_contacts(recording.flags, time))
    if scene.rotational:
        tilt = tilt_wobble(signal_rng, int(steps[-1]) + 1, PHYSICS_PERIOD, noise)[steps]
        twist = recording.twist[:, None] * scene.geometry().axis
        orientation = (Rotation.from_rotvec(sensor.orientation_error(sensor_rng, len(steps)))
                       * Rotation.from_rotvec(tilt) * Rotation.from_rotvec(twist)).as_quat()
        demonstration = Demonstration(
            time=time, state=np.concatenate((position, quaternions_to_chart(orientation, orientation[0])), axis=1),
            wrench=wrench, phase=phase, name=name, state_names=POSITION_NAMES + ROTATION_NAMES,
            wrench_names=FORCE_NAMES + TORQUE_NAMES, orientation_reference=orientation[0],
        )
    else:
        demonstration = Demonstration(time=time, state=position, wrench=wrench[:, :3], phase=phase, name=name,
                                      state_names=POSITION_NAMES, wrench_names=FORCE_NAMES)
    return SimulatedDemonstration(demonstration, recording, scene, side, plan, tool, normal, friction, person, sensor)


def simulate_family(task: str, num_demos: int, seed: int, *, start_index: int = 0, **options) -> list[Demonstration]:
    """``num_demos`` demonstrations of ``task`` in the scene of ``seed``: indices ``start_index`` onwards.

    Training and test demonstrations of one scene are disjoint index ranges, e.g.
    ``simulate_family("corner", 2, seed)`` and ``simulate_family("corner", 4, seed,
    start_index=2)``. ``options`` are those of :func:`simulate_demonstration`.
    Position-only tasks (chamfer, corner) have the state ``x, y, z`` and the force
    ``fx, fy, fz``; the funnel adds the rotation chart ``rx, ry, rz`` (relative to
    its first orientation) and the torque ``tx, ty, tz`` about the tool centre.
    """
    if not isinstance(num_demos, (int, np.integer)) or num_demos < 1:
        raise ValueError(f"num_demos must be a positive integer, got {num_demos!r}")
    scene = draw_scene(task, seed)
    return [simulate_demonstration(task, seed, start_index + offset, scene=scene, **options).demonstration
            for offset in range(int(num_demos))]
