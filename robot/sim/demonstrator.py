"""A simulated person guiding the tool through a scene: varied demonstrations with ground truth.

The person holds the tool (the robot in gravity compensation with its own damping)
and pulls it with a spring-damper hand towards a moving waypoint,

    F_hand = K_h (x_wp(t) - x) + D_h (v_wp(t) - v) + tremor(t),
    T_hand = K_hr 2 vec(q_wp(t) q^-1) + D_hr (w_wp(t) - w),

where ``q_wp`` turns about z by the waypoint's twist angle. The waypoints follow a
scene-specific plan, each segment with a minimum-jerk time profile; waypoints that
end on a surface lie ``press_depth`` inside it, so the person presses into the plate
with about ``K_h * press_depth``. Every demonstration draws its own start (a uniform
jitter around the scene's nominal start), speed, hand stiffness, press depth and
tremor (a sum of three sinusoids per axis at 6-11 Hz) from
``numpy.random.default_rng([seed, index])``, and its sensor noise from
``default_rng([seed, index, 1])``: a demonstration depends only on ``(task, seed,
index, side, options)``, never on how many are simulated together. All
demonstrations of one call are simulated as one batch.

Plans (times are nominal, divided by each demonstration's speed factor):

* valley: down onto the plate of the chosen side (0.9 s), down that plate into the
  bottom line while drifting 0.5-2 cm along +y (1.0 s), along the bottom line to its
  end (2.2 s), hold (0.5 s).
* corner: down onto the table (0.9 s), along +x into wall A (1.4 s), along wall A
  (+y) into wall B (1.4 s), a static push into the corner (0.7 s).
* hose: down onto the coupler (1.2 s), a twist of 95-100 degrees about z while
  pressing (2.0 s), hold (0.5 s); the coupler's stop ends the turn at 90 degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from phasemodels.demonstration import (
    FORCE_NAMES,
    POSITION_NAMES,
    ROTATION_NAMES,
    TORQUE_NAMES,
    Demonstration,
)
from phasemodels.io import save_demonstrations
from phasemodels.orientation import quaternions_to_chart
from robot.sim.physics import ContactParameters, Simulator, orientation_error
from robot.sim.scenes import CornerScene, HoseScene, Scene, ValleyScene, make_scene
from robot.sim.sensor import SensorModel

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class DemonstratorOptions:
    """How the simulated person demonstrates; every field can be passed to
    :func:`simulate_demonstrations` as a keyword.

    Attributes:
        hand_stiffness: nominal ``K_h`` in N/m.
        hand_damping: ``D_h`` in N s/m.
        hand_rotational_stiffness: ``K_hr`` in N m/rad.
        hand_rotational_damping: ``D_hr`` in N m s/rad.
        press_depth: nominal depth of surface waypoints inside the surface, m.
        speed: nominal speed factor (all segment durations are divided by it).
        speed_spread, stiffness_spread, press_spread: relative half-widths of the
            uniform per-demonstration factors on speed, ``K_h`` and press depth.
        start_spread: half-width in m of the uniform jitter of the start position.
        tremor: RMS of the hand's tremor force per axis in N (torque: times 1 cm).
        sensor: the F/T sensor model of the recorded wrench.
        sample_period: recording period in s (100 Hz).
        physics_period: integration step in s (1 kHz).
        contact: penalty and friction constants.
    """

    hand_stiffness: float = 800.0
    hand_damping: float = 40.0
    hand_rotational_stiffness: float = 4.0
    hand_rotational_damping: float = 0.2
    press_depth: float = 0.01
    speed: float = 1.0
    speed_spread: float = 0.2
    stiffness_spread: float = 0.2
    press_spread: float = 0.2
    start_spread: float = 0.01
    tremor: float = 0.15
    sensor: SensorModel = field(default_factory=SensorModel)
    sample_period: float = 0.01
    physics_period: float = 0.001
    contact: ContactParameters = field(default_factory=ContactParameters)

    def __post_init__(self) -> None:
        positive = ("hand_stiffness", "press_depth", "speed", "sample_period", "physics_period")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"demonstrator option {name} must be positive, got {getattr(self, name)}")
        spreads = ("speed_spread", "stiffness_spread", "press_spread")
        for name in spreads:
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"demonstrator option {name} must lie in [0, 1), got {getattr(self, name)}")
        for name in ("hand_damping", "hand_rotational_stiffness", "hand_rotational_damping", "start_spread", "tremor"):
            if getattr(self, name) < 0:
                raise ValueError(f"demonstrator option {name} must be non-negative, got {getattr(self, name)}")
        ratio = self.sample_period / self.physics_period
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"sample_period ({self.sample_period}) must be a whole multiple of physics_period ({self.physics_period})"
            )


class Plan(NamedTuple):
    """One demonstration's hand targets: ``waypoints (S+1, 3)``, ``twist (S+1,)`` radians
    about z, segment ``durations (S,)`` in s, a final ``hold`` in s, the hand's stiffness
    and the tremor sinusoids ``(3, 3)`` frequencies, amplitudes, phases per axis."""

    waypoints: np.ndarray
    twist: np.ndarray
    durations: np.ndarray
    hold: float
    hand_stiffness: float
    tremor_frequency: np.ndarray
    tremor_amplitude: np.ndarray
    tremor_phase: np.ndarray


def _factor(rng: np.random.Generator, spread: float) -> float:
    return float(rng.uniform(1.0 - spread, 1.0 + spread))


def plan_demonstration(scene: Scene, side: str, rng: np.random.Generator, options: DemonstratorOptions) -> Plan:
    """Draw one demonstration's plan for ``scene`` (see the module docstring)."""
    speed = options.speed * _factor(rng, options.speed_spread)
    stiffness = options.hand_stiffness * _factor(rng, options.stiffness_spread)
    press = options.press_depth * _factor(rng, options.press_spread)
    start = scene.default_start(side) + rng.uniform(-options.start_spread, options.start_spread, 3)
    if isinstance(scene, ValleyScene):
        waypoints, twist, durations, hold = _valley_plan(scene, side, start, press, rng)
    elif isinstance(scene, CornerScene):
        waypoints, twist, durations, hold = _corner_plan(scene, start, press, rng)
    elif isinstance(scene, HoseScene):
        waypoints, twist, durations, hold = _hose_plan(scene, start, press, rng)
    else:
        raise ValueError(f"scene: no demonstration plan for {type(scene).__name__}")
    frequency = rng.uniform(6.0, 11.0, (3, 3))
    # Three unit sinusoids of amplitude sqrt(2/3) have RMS 1 together.
    amplitude = np.full((3, 3), options.tremor * math.sqrt(2.0 / 3.0))
    phase = rng.uniform(0.0, 2 * math.pi, (3, 3))
    return Plan(waypoints, twist, np.asarray(durations) / speed, hold, stiffness, frequency, amplitude, phase)


def _valley_plan(scene: ValleyScene, side: str, start: np.ndarray, press: float, rng: np.random.Generator):
    origin = np.asarray(scene.origin)
    sign = -1.0 if side == "left" else 1.0
    normal = np.array([-sign, 0.0, 1.0]) * math.sqrt(0.5)
    lateral = start[0] - origin[0]
    # Tool-centre surface of the plate below the start, then press_depth inside it.
    on_plate = np.array([start[0], start[1], origin[2] + abs(lateral) + scene.groove_height]) - press * normal
    groove_z = origin[2] + math.sqrt(2.0) * (scene.tool_radius - press)
    in_groove = np.array([origin[0], on_plate[1] + rng.uniform(0.005, 0.02), groove_z])
    # The hand stops 2 mm past the end; friction stalls the tool ~0.6 press_depth short of it.
    at_end = np.array([origin[0], origin[1] + scene.length + 0.002, groove_z])
    waypoints = np.stack([start, on_plate, in_groove, at_end])
    return waypoints, np.zeros(4), [0.9, 1.0, 2.2], 0.5


def _corner_plan(scene: CornerScene, start: np.ndarray, press: float, rng: np.random.Generator):
    ox, oy, oz = scene.origin
    hx, hy, hz = scene.half_size
    on_table = np.array([start[0], start[1], oz + hz - press])
    wall_x = ox + scene.wall_x - hx + press
    at_wall = np.array([wall_x, start[1] + rng.uniform(-0.005, 0.01), on_table[2]])
    in_corner = np.array([wall_x, oy + scene.wall_y - hy + press, on_table[2]])
    waypoints = np.stack([start, on_table, at_wall, in_corner])
    return waypoints, np.zeros(4), [0.9, 1.4, 1.4], 0.7


def _hose_plan(scene: HoseScene, start: np.ndarray, press: float, rng: np.random.Generator):
    ox, oy, oz = scene.origin
    on_coupler = np.array([ox, oy, oz + scene.tool_radius - press])
    turn = math.radians(rng.uniform(95.0, 100.0))
    waypoints = np.stack([start, on_coupler, on_coupler])
    return waypoints, np.array([0.0, 0.0, turn]), [1.2, 2.0], 0.5


class _HandTargets:
    """Batched minimum-jerk waypoint targets of ``B`` plans with the same segment count."""

    def __init__(self, plans: Sequence[Plan], dtype: torch.dtype, device):
        tensor = lambda values: torch.tensor(np.asarray(values), dtype=dtype, device=device)  # noqa: E731
        self.waypoints = tensor([p.waypoints for p in plans])  # (B, S+1, 3)
        self.twist = tensor([p.twist for p in plans])  # (B, S+1)
        durations = tensor([p.durations for p in plans])  # (B, S)
        self.durations = durations
        self.starts = torch.cumsum(durations, dim=1) - durations  # (B, S)
        self.stiffness = tensor([p.hand_stiffness for p in plans])[:, None]
        self.tremor = (
            tensor([p.tremor_frequency for p in plans]),
            tensor([p.tremor_amplitude for p in plans]),
            tensor([p.tremor_phase for p in plans]),
        )

    def trajectory(self, times: torch.Tensor) -> "HandTrajectory":
        """Targets at all ``times`` ``(N,)`` at once (so the time loop only indexes them)."""
        batch = torch.arange(self.durations.shape[0], device=times.device)[None, :]
        index = (times[:, None, None] >= self.starts[None, :, 1:]).sum(-1)  # (N, B) segment
        start = self.starts[batch, index]
        duration = self.durations[batch, index]
        tau = ((times[:, None] - start) / duration).clamp(0.0, 1.0)
        profile = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        rate = 30.0 * tau**2 * (1.0 - tau) ** 2 / duration
        rate = torch.where((tau > 0) & (tau < 1), rate, torch.zeros_like(rate))
        first, last = self.waypoints[batch, index], self.waypoints[batch, index + 1]
        twist_first, twist_last = self.twist[batch, index], self.twist[batch, index + 1]
        frequency, amplitude, phase = self.tremor
        tremor = (amplitude * torch.sin(2 * math.pi * frequency * times[:, None, None, None] + phase)).sum(-1)
        half = 0.5 * (twist_first + profile * (twist_last - twist_first))[..., None]
        zeros = torch.zeros_like(half)
        return HandTrajectory(
            position=first + profile[..., None] * (last - first),
            velocity=rate[..., None] * (last - first),
            orientation=torch.cat((zeros, zeros, torch.sin(half), torch.cos(half)), dim=-1),
            spin=torch.cat((zeros, zeros, (rate * (twist_last - twist_first))[..., None]), dim=-1),
            tremor=tremor,
        )


class HandTrajectory(NamedTuple):
    """Hand targets ``(N, B, ...)``: waypoint position and velocity, orientation (a turn
    about z), angular velocity, and the tremor force."""

    position: torch.Tensor
    velocity: torch.Tensor
    orientation: torch.Tensor
    spin: torch.Tensor
    tremor: torch.Tensor


def _batched_trajectory(plans: Sequence[Plan], steps: int, period: float, dtype: torch.dtype) -> HandTrajectory:
    """Hand targets ``(steps, B, ...)``, each plan evaluated on its own time grid.

    Each plan is evaluated alone over its own duration (then held at its last row), so
    that vectorised transcendental kernels (sin, cos), whose rounding can depend on an
    element's position in the array, give a demonstration the same bits in any batch.
    """
    pieces = []
    for plan in plans:
        own_steps = min(steps, int(math.ceil((plan.durations.sum() + plan.hold) / period)) + 1)
        piece = _HandTargets([plan], dtype, None).trajectory(torch.arange(own_steps, dtype=dtype) * period)
        pieces.append([torch.cat((part, part[-1:].expand(steps - own_steps, *part.shape[1:])), dim=0) for part in piece])
    return HandTrajectory(*(torch.cat(parts, dim=1) for parts in zip(*pieces)))


def _hand_wrench(
    targets: _HandTargets, trajectory: HandTrajectory, step: int, sim: Simulator, options: DemonstratorOptions
) -> torch.Tensor:
    """The hand's wrench ``(B, 6)`` on the tool at physics step ``step``."""
    state = sim.state
    tremor = trajectory.tremor[step]
    force = (
        targets.stiffness * (trajectory.position[step] - state.position)
        + options.hand_damping * (trajectory.velocity[step] - state.velocity)
        + tremor
    )
    torque = (
        options.hand_rotational_stiffness * orientation_error(trajectory.orientation[step], state.orientation)
        + options.hand_rotational_damping * (trajectory.spin[step] - state.angular_velocity)
        + 0.01 * tremor
    )
    return torch.cat((force, torque), dim=-1)


def _resolve_sides(scene: Scene, num_demos: int, sides) -> list[str]:
    if sides is None:
        return [scene.sides[index % len(scene.sides)] for index in range(num_demos)]
    if isinstance(sides, str):
        sides = [sides] * num_demos
    sides = list(sides)
    if len(sides) != num_demos:
        raise ValueError(f"sides: got {len(sides)} sides for {num_demos} demonstrations")
    return [scene.check_side(side) for side in sides]


def _options(options: dict) -> DemonstratorOptions:
    known = {f.name for f in fields(DemonstratorOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown demonstrator option(s) {unknown}; known: {sorted(known)}")
    return DemonstratorOptions(**options)


def simulate_demonstrations(
    task: str,
    num_demos: int,
    seed: int,
    *,
    sides: str | Sequence[str] | None = None,
    **options,
) -> list[Demonstration]:
    """Simulate ``num_demos`` demonstrations of ``task`` (``"valley"``, ``"corner"``, ``"hose"``).

    Args:
        task: scene name.
        num_demos: how many demonstrations (at least 1).
        seed: seed of every random choice; the same arguments give the same result
            bit for bit.
        sides: valley only: ``"left"``/``"right"`` for all, one per demonstration, or
            ``None`` to alternate, starting on the left.
        **options: fields of :class:`DemonstratorOptions`.

    Returns:
        Demonstrations sampled every ``sample_period`` from time 0, with ground-truth
        ``phase``. Valley and corner: state ``x, y, z`` and wrench ``fx, fy, fz``; hose:
        state ``x, y, z, rx, ry, rz`` (rotation vector relative to the start
        orientation, ``orientation_reference``) and wrench ``fx .. tz``.
    """
    return simulate_demonstration_sets(task, [(num_demos, seed)], sides=sides, **options)[0]


def simulate_demonstration_sets(
    task: str,
    requests: Sequence[tuple[int, int]],
    *,
    sides: str | Sequence[str] | None = None,
    **options,
) -> list[list[Demonstration]]:
    """``[simulate_demonstrations(task, num_demos, seed, ...) for num_demos, seed in requests]``, bit for bit,
    in one simulator batch.

    A step of the batched simulator costs about as much for thirty runs as for one, so
    an evaluation over many seeds simulates them together (a run does not depend on its
    batch: see :mod:`robot.sim.physics`).
    """
    scene = make_scene(task)
    config = _options(options)
    jobs = []  # (request, index, seed, side, plan) per demonstration
    for request, (num_demos, seed) in enumerate(requests):
        if not isinstance(num_demos, (int, np.integer)) or num_demos < 1:
            raise ValueError(f"num_demos must be a positive integer, got {num_demos!r}")
        for index, side in enumerate(_resolve_sides(scene, int(num_demos), sides)):
            plan = plan_demonstration(scene, side, np.random.default_rng([seed, index]), config)
            jobs.append((request, index, seed, side, plan))
    recording = _simulate(scene, [plan for *_, plan in jobs], config)
    sets: list[list[Demonstration]] = [[] for _ in requests]
    for column, (request, index, seed, side, plan) in enumerate(jobs):
        sets[request].append(_demonstration(task, scene, config, recording, column, index, seed, side, plan))
    return sets


def _demonstration(
    task: str, scene: Scene, config: DemonstratorOptions, recording: dict[str, np.ndarray],
    column: int, index: int, seed: int, side: str, plan: Plan,
) -> Demonstration:
    """Demonstration ``index`` of ``seed``, read by its sensor from run ``column`` of the batch's recording."""
    length = int(math.floor((plan.durations.sum() + plan.hold) / config.sample_period + 1e-9)) + 1
    noise_rng = np.random.default_rng([seed, index, 1])
    wrench = config.sensor.measure(recording["wrench"][:length, column], noise_rng)
    position = config.sensor.measure_position(recording["position"][:length, column], noise_rng)
    time = np.arange(length) * config.sample_period
    label = f"{task}-seed{seed}-{index:03d}" + (f"-{side}" if len(scene.sides) > 1 else "")
    phase = recording["phase"][:length, column]
    if not scene.rotational:
        return Demonstration(time=time, state=position, wrench=wrench[:, :3], phase=phase, name=label,
                             state_names=POSITION_NAMES, wrench_names=FORCE_NAMES)
    quaternions = recording["orientation"][:length, column]
    chart = quaternions_to_chart(quaternions, quaternions[0])
    return Demonstration(
        time=time,
        state=np.concatenate((position, chart), axis=1),
        wrench=wrench,
        phase=phase,
        name=label,
        state_names=POSITION_NAMES + ROTATION_NAMES,
        wrench_names=FORCE_NAMES + TORQUE_NAMES,
        orientation_reference=quaternions[0],
    )


@torch.inference_mode()  # nothing here is differentiated: no autograd bookkeeping of every operation
def _simulate(scene: Scene, plans: Sequence[Plan], options: DemonstratorOptions) -> dict[str, np.ndarray]:
    """Run all plans as one batch; arrays ``(samples, B, ...)`` of exact readings."""
    dtype = torch.float64
    targets = _HandTargets(plans, dtype, None)
    start = targets.waypoints[:, 0]
    orientation = torch.tensor(np.tile(IDENTITY, (len(plans), 1)), dtype=dtype)
    sim = Simulator(
        scene.plate_set(dtype),
        start,
        orientation,
        robot=scene.robot_parameters(),
        contact=options.contact,
        extra=scene.extra_wrench(),
        physics_period=options.physics_period,
    )
    per_sample = int(round(options.sample_period / options.physics_period))
    end = max(float(p.durations.sum() + p.hold) for p in plans)
    samples = int(math.floor(end / options.sample_period + 1e-9)) + 1
    steps = samples * per_sample
    trajectory = _batched_trajectory(plans, steps, options.physics_period, dtype)
    positions, orientations, wrenches, phases = [], [], [], []
    for step in range(steps):
        before = sim.state
        contact = sim.step(_hand_wrench(targets, trajectory, step, sim, options))
        if step % per_sample == 0:
            positions.append(before.position)
            orientations.append(before.orientation)
            wrenches.append(torch.cat((contact.force, contact.torque), dim=-1))
            phases.append(scene.phase(contact.touching))
    return {
        "position": torch.stack(positions).numpy(),
        "orientation": torch.stack(orientations).numpy(),
        "wrench": torch.stack(wrenches).numpy(),
        "phase": torch.stack(phases).numpy(),
    }


def write_demonstrations(task: str, num_demos: int, seed: int, out_dir, overwrite: bool = False, **options) -> list[Path]:
    """Simulate demonstrations and write them as ``out_dir/{task}_{i:03d}.csv``.

    Uses :func:`phasemodels.io.save_demonstrations` (columns ``time, x, y, z,
    [qx, qy, qz, qw], fx, fy, fz, [tx, ty, tz], phase``, full float precision),
    which writes every file through :func:`phasemodels.files.write_atomically`:
    without ``overwrite`` an existing file (also one that another process creates
    meanwhile) raises :class:`FileExistsError` and is left as it was. Returns the
    written paths.
    """
    demos = simulate_demonstrations(task, num_demos, seed, **options)
    return save_demonstrations(demos, Path(out_dir), stem=task, fmt="csv", overwrite=overwrite)
