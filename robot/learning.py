"""Learning one impedance primitive per phase from segmented demonstrations.

Following Suomalainen & Kyrki (Humanoids 2017; summarised in ICRA 2019, Sect. III-B),
for each phase:

1. **Desired direction** ``v_d``: every moving sample defines the *friction-dependent
   sector* of commanded force directions that produce its observed sliding. With
   ``v_a`` the unit velocity and ``f_hat`` the unit measured environment force, the
   sector is the great-circle arc ``{normalize(a v_a - b f_hat), a, b >= 0}``
   (methods.md 1.3), from grazing (``v_a``) to the friction-cone boundary
   (``-f_hat``); in free space it degenerates to ``{v_a}``. The sectors of all samples
   of all demonstrations are intersected on the sphere; ``v_d`` is a direction of
   the intersection.
2. **Speed** ``v``: the median of the moving samples' velocity along ``v_d``.
3. **Compliant axes**: PCA of the motion orthogonal to ``v_d``; the Bayesian
   information criterion chooses how many principal axes are compliant
   (stiffness 0), ``K = k_s (I - sum_c c c^T)``.

Rotational phases (states with ``rx, ry, rz``) get the same treatment for the
angular velocity (increments of the rotation chart) with the measured torque.

Choices the papers leave open, made here:

* Velocities are differences over 6 samples centred on each step (60 ms at 100 Hz,
  :func:`step_velocities`), paired with the wrench at ``t`` (the sample that drives
  step ``t``, as in the model): encoder noise of 50 um on the pose is 7 mm/s per
  axis in a forward difference at 100 Hz, 1.2 mm/s over the window. A step belongs to
  the phase the model (Viterbi) or the given labels assign to it.
* *Moving* samples are those faster than ``max(min_speed, 0.1 x`` the phase's 90th
  percentile speed``)``; slower samples carry no direction and are left out of 1-2.
  A sample is *in contact* when ``|f| > contact_force``; a sector whose ``-f_hat``
  does not point forward (``-f_hat . v_a <= 0``, the environment pushing the tool
  along) degenerates to ``{v_a}`` like free space.
* Intersection with a tolerance: the sectors of different demonstrations intersect
  in single points or not at all under noise, so each candidate direction gets a
  score, the sum over demonstrations of the fraction of that demonstration's moving
  samples whose sector lies within ``tolerance`` (default 5 degrees) of it; every
  demonstration weighs the same, however long. Candidates are a Fibonacci grid on
  the sphere (about 2.5 degrees apart), refined once around the winner (about
  0.5 degrees apart).
* Among the directions with the best score, ``v_d`` is the one closest to the mean
  unit velocity of the moving samples. Scores within 5 % per demonstration of the
  best count as tied (``TIE_FRACTION``): a few percent of the samples are bounces
  and tremor whose velocity points anywhere, and demanding their sectors too would
  let them pick the direction. When all sectors agree,
  this is the grazing edge ``v_a`` of the common sector: the setpoint then runs
  along the surface instead of into it, so the spring force does not grow without
  bound while the phase lasts.
* A phase with fewer than ``MIN_MOVING`` moving samples, or fewer than 10 % of its
  samples moving, is *static*: speed 0 (the
  setpoint stays where the phase began), ``v_d`` the mean of ``-f_hat`` (recorded
  for information only).
* PCA is of the uncentred second moments of the orthogonal velocity
  ``e_t = (I - v_d v_d^T) v_t`` over all the phase's samples. The model with ``q``
  compliant axes gives the first ``q`` principal axes their own (maximum-likelihood)
  variance, at least that of a stiff axis, and the others the variance a *stiff* axis shows, ``sigma_0^2`` with
  ``sigma_0 = max(stiff_fraction * v, min_speed)``: motion slower than a quarter of the
  commanded speed is taken as tracking error, not compliance. BIC
  ``-2 log L_q + p_q log n`` with ``p_q = q`` variances plus ``q (2 d - q - 1) / 2``
  frame angles (``d`` = 2 dimensions orthogonal to ``v_d``, 3 when there is no
  direction) picks ``q``.
* Preload (not in the papers): a phase's setpoint starts where the spring pushes
  with the median of ``-f`` over the phase's samples, the force the demonstrator
  kept up against the environment (its stiff part; see
  :class:`robot.primitives.ImpedancePrimitive`). The grazing ``v_d`` alone carries
  no normal load, and a tool that slides with none loses the surface.
* Stiffness magnitudes ``k_s`` (N/m) and ``k_rot`` (N m/rad) are arguments: the
  papers give no values. A phase without rotation (median angular speed below
  ``min_angular_speed``) holds its orientation: angular speed 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

import inference
from phasemodels.demonstration import Demonstration

from robot.primitives import ImpedancePrimitive

__all__ = [
    "DirectionFit",
    "compliant_axes",
    "desired_direction",
    "fibonacci_sphere",
    "learn_primitive",
    "learn_primitives",
    "phase_order",
    "phase_samples",
    "step_velocities",
    "sector_distance",
]

MIN_MOVING = 5
STATIC_FRACTION = 0.1
COARSE_GRID = 6000
FINE_GRID = 1500
# Directions scoring within this fraction (per demonstration) of the best count as tied.
TIE_FRACTION = 0.05


def fibonacci_sphere(count: int) -> np.ndarray:
    """``(count, 3)`` nearly uniform unit vectors (a Fibonacci lattice)."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    radius = np.sqrt(1.0 - z * z)
    angle = math.pi * (3.0 - math.sqrt(5.0)) * index
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)


def _cap(centre: np.ndarray, radius: float, count: int) -> np.ndarray:
    """``(count, 3)`` Fibonacci points in the spherical cap of ``radius`` (rad) around ``centre``."""
    index = np.arange(count) + 0.5
    z = 1.0 - (1.0 - math.cos(radius)) * index / count
    ring = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    angle = math.pi * (3.0 - math.sqrt(5.0)) * index
    local = np.stack([ring * np.cos(angle), ring * np.sin(angle), z], axis=1)
    helper = np.array([1.0, 0.0, 0.0]) if abs(centre[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = np.cross(centre, helper)
    first /= np.linalg.norm(first)
    second = np.cross(centre, first)
    return local @ np.stack([first, second, centre])


def sector_distance(directions: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Angle (rad) ``(G, n)`` from each direction ``(G, 3)`` to each sector arc.

    Arc ``i`` is the shorter great-circle arc from unit ``start[i]`` to unit ``end[i]``
    (``(n, 3)`` each; equal rows give a point).
    """
    normal = np.cross(start, end)
    norm = np.linalg.norm(normal, axis=1)
    is_arc = norm > 1e-9
    normal = np.where(is_arc[:, None], normal / np.where(is_arc, norm, 1.0)[:, None], 0.0)
    to_start = np.arccos(np.clip(directions @ start.T, -1.0, 1.0))
    to_end = np.arccos(np.clip(directions @ end.T, -1.0, 1.0))
    off_plane = directions @ normal.T
    # Inside the wedge between the great circles through the normal and either end.
    inside = (directions @ np.cross(normal, start).T >= 0) & (directions @ np.cross(end, normal).T >= 0)
    inside &= is_arc[None, :]
    return np.where(inside, np.arcsin(np.clip(np.abs(off_plane), 0.0, 1.0)), np.minimum(to_start, to_end))


@dataclass(frozen=True)
class DirectionFit:
    """The chosen desired direction of one phase and how it was found.

    Attributes:
        direction: ``(3,)`` unit ``v_d``.
        score: its score (demonstrations' fractions of samples whose sector contains it).
        max_score: the number of demonstrations with moving samples (a full intersection).
        num_moving: moving samples used.
        static: whether the phase had too few moving samples.
    """

    direction: np.ndarray
    score: float
    max_score: float
    num_moving: int
    static: bool


def _moving(speed: np.ndarray, min_speed: float) -> np.ndarray:
    if speed.size == 0:
        return np.zeros(0, dtype=bool)
    return speed > max(min_speed, 0.1 * float(np.percentile(speed, 90)))


def desired_direction(
    velocity: np.ndarray,
    force: np.ndarray,
    demo_index: np.ndarray,
    *,
    tolerance: float = math.radians(5.0),
    min_speed: float = 0.005,
    contact_force: float = 1.0,
) -> DirectionFit:
    """The direction in the most sectors (see the module docstring).

    Args:
        velocity: ``(n, 3)`` velocities of the phase's samples.
        force: ``(n, 3)`` environment force (or torque) on the tool at those samples.
        demo_index: ``(n,)`` which demonstration each sample is from.
        tolerance: angle (rad) within which a direction counts as inside a sector.
        min_speed: slowest speed (units of ``velocity``) that counts as moving.
        contact_force: smallest ``|force|`` that counts as contact.
    """
    speed = np.linalg.norm(velocity, axis=1)
    moving = _moving(speed, min_speed)
    if moving.sum() < max(MIN_MOVING, STATIC_FRACTION * len(speed)):
        magnitude = np.linalg.norm(force, axis=1)
        touching = magnitude > contact_force
        push = -(force[touching] / magnitude[touching, None]).mean(0) if touching.any() else np.zeros(3)
        norm = np.linalg.norm(push)
        return DirectionFit(push / norm if norm > 0 else np.zeros(3), 0.0, 0.0, int(moving.sum()), True)
    start = velocity[moving] / speed[moving, None]
    magnitude = np.linalg.norm(force[moving], axis=1)
    boundary = -force[moving] / np.maximum(magnitude, 1e-300)[:, None]
    sliding = (magnitude > contact_force) & ((boundary * start).sum(1) > 0)
    end = np.where(sliding[:, None], boundary, start)
    demos = demo_index[moving]
    _, inverse, counts = np.unique(demos, return_inverse=True, return_counts=True)
    weight = 1.0 / counts[inverse]
    mean_velocity = start.mean(0)
    mean_velocity /= max(np.linalg.norm(mean_velocity), 1e-300)

    def best(candidates: np.ndarray) -> tuple[np.ndarray, float]:
        score = (sector_distance(candidates, start, end) <= tolerance).astype(np.float64) @ weight
        tied = score >= score.max() - TIE_FRACTION * len(counts)
        closeness = candidates[tied] @ mean_velocity
        return candidates[tied][int(np.argmax(closeness))], float(score.max())

    coarse, _ = best(fibonacci_sphere(COARSE_GRID))
    spacing = math.sqrt(4.0 * math.pi / COARSE_GRID)
    fine = np.vstack([_cap(coarse, 2.0 * spacing + tolerance, FINE_GRID), coarse[None]])
    direction, score = best(fine)
    return DirectionFit(direction, score, float(len(counts)), int(moving.sum()), False)


def compliant_axes(motion: np.ndarray, direction: np.ndarray | None, stiff_std: float) -> tuple[np.ndarray, list[float]]:
    """Compliant axes ``(q, 3)`` by PCA and BIC, and the BIC of each ``q``.

    Args:
        motion: ``(n, 3)`` velocities of the phase's samples.
        direction: unit ``v_d`` (its component is removed first), or ``None``.
        stiff_std: ``sigma_0``, the standard deviation of a stiff axis' velocity.
    """
    if direction is not None and np.linalg.norm(direction) > 0:
        projector = np.eye(3) - np.outer(direction, direction)
        dims = 2
    else:
        projector = np.eye(3)
        dims = 3
    orthogonal = motion @ projector
    n = max(len(orthogonal), 1)
    moments = orthogonal.T @ orthogonal / n
    values, vectors = np.linalg.eigh(projector @ moments @ projector)
    order = np.argsort(values)[::-1][:dims]
    values, vectors = np.clip(values[order], 1e-300, None), vectors[:, order].T
    stiff = max(stiff_std, 1e-12) ** 2
    bic = []
    for q in range(dims + 1):
        variances = np.concatenate([np.maximum(values[:q], stiff), np.full(dims - q, stiff)])
        log_likelihood = -0.5 * n * np.sum(np.log(2 * math.pi * variances) + values / variances)
        parameters = q + q * (2 * dims - q - 1) // 2
        bic.append(float(-2.0 * log_likelihood + parameters * math.log(n)))
    q = int(np.argmin(bic))
    return vectors[:q], bic


def step_velocities(demo: Demonstration, half_width: int = 3) -> np.ndarray:
    """``(L - 1, m)`` velocity of every step ``t -> t + 1``, over a window of samples.

    The difference ``(s_b - s_a) / (t_b - t_a)`` with ``a = t + 1 - half_width`` and
    ``b = t + half_width`` (clipped to the demonstration) is centred on the step;
    ``half_width = 1`` is the plain forward difference.
    """
    steps = demo.num_samples - 1
    index = np.arange(steps)
    first = np.clip(index + 1 - half_width, 0, steps)
    last = np.clip(index + half_width, 0, steps)
    return (demo.state[last] - demo.state[first]) / (demo.time[last] - demo.time[first])[:, None]


def phase_samples(
    demos: Sequence[Demonstration], labels: Sequence[np.ndarray], half_width: int = 3
) -> dict[str, np.ndarray]:
    """Per step of every demonstration: velocity, wrench, label and demonstration index.

    Returns a dict with ``velocity (n, m)`` (:func:`step_velocities`), ``wrench (n, w)``,
    ``label (n,)`` and ``demo (n,)`` over all steps of all demonstrations
    (``n = sum(L_i - 1)``).
    """
    rows = []
    for index, (demo, label) in enumerate(zip(demos, labels)):
        steps = demo.num_samples - 1
        label = np.asarray(label)
        if label.shape not in ((steps,), (steps + 1,)):
            raise ValueError(
                f"labels[{index}] ({demo.name}): shape {label.shape}; expected ({steps},) or ({steps + 1},)"
            )
        rows.append(
            {
                "velocity": step_velocities(demo, half_width),
                "wrench": demo.wrench[:-1],
                "label": label[:steps].astype(np.int64),
                "demo": np.full(steps, index),
            }
        )
    return {key: np.concatenate([row[key] for row in rows]) for key in rows[0]}


def phase_order(labels: Sequence[np.ndarray], num_phases: int, min_run: int = 5) -> tuple[list[int], list[float]]:
    """The order in which phases appear in a segmentation, and each phase's order time.

    A phase *appears* where it first lasts ``min_run`` consecutive steps (a few stray
    labels do not count; a phase that never lasts that long appears at its first
    step). Its order time is the median over demonstrations of the fraction of the
    demonstration elapsed there (demonstrations without the phase do not vote; a
    phase that never appears gets ``inf`` and comes last). Returns the phases sorted
    by order time and the order times ``(K,)``.
    """
    firsts: list[list[float]] = [[] for _ in range(num_phases)]
    for label in labels:
        label = np.asarray(label)
        if label.size == 0:
            continue
        run_starts = np.flatnonzero(np.r_[True, label[1:] != label[:-1]])
        run_lengths = np.diff(np.r_[run_starts, len(label)])
        for phase in np.unique(label):
            if not 0 <= phase < num_phases:
                continue
            mine = label[run_starts] == phase
            long_runs = run_starts[mine & (run_lengths >= min_run)]
            first = long_runs[0] if len(long_runs) else run_starts[mine][0]
            firsts[int(phase)].append(float(first) / max(len(label) - 1, 1))
    times = [float(np.median(first)) if first else math.inf for first in firsts]
    return sorted(range(num_phases), key=lambda phase: (times[phase], phase)), times


def learn_primitive(
    velocity: np.ndarray,
    wrench: np.ndarray,
    demo_index: np.ndarray,
    *,
    rotational: bool,
    stiffness: float,
    rotational_stiffness: float,
    phase: int = -1,
    tolerance: float = math.radians(5.0),
    min_speed: float = 0.005,
    min_angular_speed: float = 0.05,
    contact_force: float = 1.0,
    contact_torque: float = 0.05,
    stiff_fraction: float = 0.25,
) -> ImpedancePrimitive:
    """One phase's primitive from its samples: ``velocity (n, m)``, ``wrench (n, w)``, ``demo_index (n,)``."""
    fit = desired_direction(
        velocity[:, :3], wrench[:, :3], demo_index, tolerance=tolerance, min_speed=min_speed, contact_force=contact_force
    )
    speed = 0.0
    if not fit.static:
        moving = _moving(np.linalg.norm(velocity[:, :3], axis=1), min_speed)
        speed = max(float(np.median(velocity[moving, :3] @ fit.direction)), 0.0)
    axes, bic = compliant_axes(velocity[:, :3], fit.direction, max(stiff_fraction * speed, min_speed))
    info: dict[str, Any] = {
        "num_samples": int(len(velocity)),
        "num_moving": fit.num_moving,
        "static": fit.static,
        "sector_score": fit.score,
        "sector_max_score": fit.max_score,
        "bic": bic,
    }
    options: dict[str, Any] = {}
    if rotational:
        angular, torque = velocity[:, 3:6], wrench[:, 3:6] if wrench.shape[1] >= 6 else np.zeros((len(wrench), 3))
        turning = np.median(np.linalg.norm(angular, axis=1)) >= min_angular_speed if len(angular) else False
        angular_fit = None
        if turning:
            angular_fit = desired_direction(
                angular, torque, demo_index, tolerance=tolerance, min_speed=min_angular_speed, contact_force=contact_torque
            )
            turning = not angular_fit.static
        if turning:
            moving = _moving(np.linalg.norm(angular, axis=1), min_angular_speed)
            angular_speed = max(float(np.median(angular[moving] @ angular_fit.direction)), 0.0)
            angular_direction = angular_fit.direction
        else:
            angular_speed, angular_direction = 0.0, np.zeros(3)
        rot_axes, rot_bic = compliant_axes(
            angular, angular_direction if turning else None, max(stiff_fraction * angular_speed, min_angular_speed)
        )
        info["rotational_bic"] = rot_bic
        options = dict(
            angular_direction=angular_direction,
            angular_speed=angular_speed,
            rotational_stiffness=rotational_stiffness,
            rotational_compliant_axes=rot_axes,
        )
    # The demonstrator's median push against the environment in this phase: the tool
    # feels -f from the environment, so the hand supplied +(-f) = the preload.
    preload = -np.median(wrench[:, :3], axis=0) if len(wrench) else np.zeros(3)
    info["preload"] = preload.tolist()
    return ImpedancePrimitive(
        direction=fit.direction,
        speed=speed,
        stiffness=stiffness,
        compliant_axes=axes,
        preload=preload,
        rotational=rotational,
        phase=phase,
        info=info,
        **options,
    )


def learn_primitives(
    model,
    demos: Sequence[Demonstration],
    labels: Sequence[np.ndarray] | None = None,
    stiffness: float = 800.0,
    rotational_stiffness: float = 5.0,
    **options,
) -> list[ImpedancePrimitive]:
    """One impedance primitive per phase of ``model``, learned from ``demos``.

    Args:
        model: a fitted :class:`phasemodels.InputDrivenARHMM` (its phases are the
            Viterbi paths ``inference.viterbi(model, demos)`` unless ``labels`` are given).
        demos: the demonstrations (position states, or position + rotation chart).
        labels: optional per-demonstration phase labels, ``(L_i - 1,)`` or ``(L_i,)``
            integers in ``0..K-1`` (e.g. ground truth); ``model`` may then be ``None``.
        stiffness: ``k_s`` in N/m; rotational_stiffness: ``k_rot`` in N m/rad.
        **options: ``tolerance`` (rad), ``min_speed``, ``min_angular_speed``,
            ``contact_force``, ``contact_torque``, ``stiff_fraction`` of
            :func:`learn_primitive`.

    Returns:
        ``K`` primitives, ``primitives[k].phase == k``; a phase without samples gets a
        stiff, static primitive (``info["num_samples"] == 0``). ``info["order_time"]``
        holds the phase's order time of :func:`phase_order` (the sequencer's default
        phase order; ``None`` for a phase that never appears), ``info["duration"]`` the
        median time (s) a demonstration spends in it (``None`` likewise).
    """
    if isinstance(demos, Demonstration):
        demos = [demos]
    demos = list(demos)
    if not demos:
        raise ValueError("demos: need at least one demonstration")
    if labels is None:
        if model is None:
            raise ValueError("learn_primitives needs a model or labels")
        paths = inference.viterbi(model, demos).cpu().numpy()
        labels = [path[: demo.num_samples - 1] for path, demo in zip(paths, demos)]
    elif len(labels) != len(demos):
        raise ValueError(f"labels: got {len(labels)} label arrays for {len(demos)} demonstrations")
    names = demos[0].state_names
    if tuple(names[:3]) != ("x", "y", "z"):
        raise ValueError(f"{demos[0].name}: state must start with x, y, z; got {names}")
    rotational = tuple(names[3:6]) == ("rx", "ry", "rz")
    samples = phase_samples(demos, labels)
    num_phases = model.n_phases if model is not None else int(samples["label"].max()) + 1
    if samples["label"].min() < 0 or samples["label"].max() >= num_phases:
        raise ValueError(f"labels must lie in 0..{num_phases - 1}")
    per_demo = [samples["label"][samples["demo"] == i] for i in range(len(demos))]
    _, order_times = phase_order(per_demo, num_phases)
    period = float(np.median([demo.sample_period for demo in demos]))
    primitives = []
    for phase in range(num_phases):
        rows = samples["label"] == phase
        primitives.append(
            learn_primitive(
                samples["velocity"][rows],
                samples["wrench"][rows],
                samples["demo"][rows],
                rotational=rotational,
                stiffness=stiffness,
                rotational_stiffness=rotational_stiffness,
                phase=phase,
                **options,
            )
        )
        # JSON has no infinity: a phase that never appears has no order time.
        primitives[-1].info["order_time"] = order_times[phase] if math.isfinite(order_times[phase]) else None
        durations = [period * int(np.sum(label == phase)) for label in per_demo if np.any(label == phase)]
        primitives[-1].info["duration"] = float(np.median(durations)) if durations else None
    return primitives
