"""The online sequencer: filter the phase from live pose and wrench, run that phase's primitive.

Per control tick::

    backend.tick(); reading = backend.read()
    p = PhaseFilter(model).update(state, wrench)      # predictive p(rho_t | z_1..z_t)
    phase = decide(p)                                  # monotone in the phase order
    command = executor.step(state)                     # primitive of `phase`, smooth switch
    backend.send(command)

``state`` is the model's layout: the position, plus the rotation-vector chart of the
orientation relative to the orientation reference for rotational models; ``wrench``
is the first 3 or all 6 measured components, as ``model.wrench_names`` says.

Phase decision rule. Phases are ranked by ``phase_order`` (default: the order in
which they first appear in the training segmentation, ``info["order_time"]`` of the
primitives). The predictive argmax ``j`` replaces the current phase ``c`` when

* ``j`` comes later in the order than ``c``: once the argmax has been later than
  ``c`` for ``confirm_ticks`` consecutive ticks, the *next* phase in the order
  becomes active (one phase at a time: the tasks pass through every phase, and an
  impact can make the filter overshoot, e.g. to the corner phase when the box
  meets the first wall), or
* ``j`` comes earlier and its probability has been at least ``backward_confidence``
  for ``backward_ticks`` consecutive ticks (the model says so with high confidence).

After a switch (and at the start) the phase stays for ``dwell_ticks`` ticks before
the rule looks again: a new primitive starts at rest, and a tool at rest in contact
looks like the final, static phase to the filter until the primitive has it moving.
A *static* phase (a primitive with zero speed: a pause of the demonstrator between
two motions) gives way to the next phase in the order after ``static_timeout``
times its median demonstrated duration (``info["duration"]``) at the latest: a
held tool shows the filter nothing new, so it would never leave the pause.
A run starts in the first phase of the order (a task starts at its beginning; if
the robot starts further on, the forward rule gets there). The controller acts on the predictive
probabilities, never on the filtered ones: the step about to happen has no
observation yet.

A run ends cleanly (zero wrench sent, reason recorded) on a safety limit, when the
backend ends, or when ``backend.success()`` has held for ``success_hold`` seconds.
A backend without a success test (FRI) ends when the task's last phase has ended
(:meth:`Sequencer.finished`), or when someone calls :meth:`Sequencer.stop`.

Every measurement passes :meth:`SafetyLimits.implausible` before the filter sees it;
one that fails is logged with a zero command (its phase and probabilities repeat the
previous tick's), never fed to the filter, and ends the run as a safety stop.
"""

from __future__ import annotations

import math
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
import torch
from scipy.spatial.transform import Rotation

import inference

from phasemodels.files import write_atomically

from robot.backend import Backend, Ending, RobotReading
from robot.fast_filter import FastPhaseFilter
from robot.primitives import ImpedancePrimitive, PrimitiveExecutor
from robot.safety import SafetyLimits

__all__ = ["PhaseDecider", "RunLog", "Sequencer", "default_phase_order", "single_threaded_torch"]

POSITION = ("x", "y", "z")
QUATERNION = ("qx", "qy", "qz", "qw")
FORCE = ("fx", "fy", "fz")
TORQUE = ("tx", "ty", "tz")
COMMANDED = tuple(f"commanded_{name}" for name in FORCE + TORQUE)
_LOG_KEYS = ("time", "position", "orientation", "wrench", "commanded", "phase", "probabilities", "true_phase")


class PhaseDecider:
    """The monotone phase decision rule of the module docstring.

    Args:
        order: the phases in their task order (a permutation of ``0..K-1``).
        confirm_ticks: ticks the argmax must stay later than the current phase.
        dwell_ticks: ticks a phase stays active after a switch before the rule looks again.
        timeout_ticks: per phase, ticks after which it gives way to the next phase in
            the order whatever the filter says (``None``: never).
        backward_confidence: probability an earlier phase needs to be switched back to.
        backward_ticks: ticks it must keep that probability.
    """

    def __init__(
        self,
        order: Sequence[int],
        confirm_ticks: int = 3,
        backward_confidence: float = 0.99,
        backward_ticks: int = 20,
        dwell_ticks: int = 20,
        timeout_ticks: Sequence[int | None] | None = None,
    ):
        order = [int(phase) for phase in order]
        if sorted(order) != list(range(len(order))):
            raise ValueError(f"phase_order must be a permutation of 0..{len(order) - 1}, got {order}")
        if confirm_ticks < 1 or backward_ticks < 1 or dwell_ticks < 0:
            raise ValueError("confirm_ticks and backward_ticks must be at least 1, dwell_ticks at least 0")
        if not 0.5 < backward_confidence <= 1.0:
            raise ValueError(f"backward_confidence must lie in (0.5, 1], got {backward_confidence}")
        self.order = order
        self.rank = np.empty(len(order), dtype=np.int64)
        self.rank[order] = np.arange(len(order))
        self.confirm_ticks, self.backward_confidence, self.backward_ticks = confirm_ticks, backward_confidence, backward_ticks
        self.dwell_ticks = dwell_ticks
        self.timeout_ticks = list(timeout_ticks) if timeout_ticks is not None else [None] * len(order)
        if len(self.timeout_ticks) != len(order):
            raise ValueError(f"timeout_ticks: got {len(self.timeout_ticks)} entries for {len(order)} phases")
        self._dwell = 0
        self.phase: int = order[0]
        self._candidate = -1
        self._streak = 0

    @property
    def ticks_in_phase(self) -> int:
        """Ticks decided since the active phase became active (at the start or a switch)."""
        return self._dwell

    def decide(self, probabilities: np.ndarray) -> int:
        """The phase to run now, given the predictive probabilities ``(K,)``."""
        best = int(np.argmax(probabilities))
        rank = self.rank
        self._dwell += 1
        if self._dwell <= self.dwell_ticks:
            return self.phase
        limit = self.timeout_ticks[self.phase]
        if limit is not None and self._dwell > limit and rank[self.phase] + 1 < len(self.order):
            self.phase = self.order[rank[self.phase] + 1]
            self._candidate, self._streak, self._dwell = -1, 0, 0
            return self.phase
        if rank[best] > rank[self.phase]:
            candidate = self.order[rank[self.phase] + 1]
            needed = self.confirm_ticks
        elif rank[best] < rank[self.phase] and probabilities[best] >= self.backward_confidence:
            candidate, needed = best, self.backward_ticks
        else:
            self._candidate, self._streak = -1, 0
            return self.phase
        self._streak = self._streak + 1 if candidate == self._candidate else 1
        self._candidate = candidate
        if self._streak >= needed:
            self.phase = candidate
            self._candidate, self._streak, self._dwell = -1, 0, 0
        return self.phase


@dataclass
class RunLog:
    """What happened in one run: one row per control tick.

    Attributes:
        time: ``(T,)`` s; position ``(T, 3)``; orientation ``(T, 4)``; wrench ``(T, 6)``
            measured; commanded ``(T, 6)``; phase ``(T,)`` the sequencer's decision;
            probabilities ``(T, K)`` predictive; true_phase ``(T,)`` the backend's
            ground truth (``-1`` where unknown).
        rotational, torques: whether the log has quaternion and torque columns.
        stop_reason: why the run ended (``"success"``, a safety limit, ``"backend ended"``).
        success: ``backend.success()`` at the end, or ``None`` if the backend has no such test.
        ending: how it ended, a :class:`robot.backend.Ending`.
    """

    time: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    wrench: np.ndarray
    commanded: np.ndarray
    phase: np.ndarray
    probabilities: np.ndarray
    true_phase: np.ndarray
    rotational: bool = False
    torques: bool = False
    stop_reason: str = ""
    success: bool | None = None
    info: dict = field(default_factory=dict)
    ending: Ending = Ending.ENDED

    @property
    def duration(self) -> float:
        """Time of the last tick in s (0 for an empty run)."""
        return float(self.time[-1]) if len(self.time) else 0.0

    def to_dataframe(self) -> pd.DataFrame:
        """Columns ``time, x, y, z, [qx..qw], fx, fy, fz, [tx, ty, tz], phase,
        commanded_fx .. commanded_tz, true_phase, p_0 .. p_{K-1}``."""
        columns: dict[str, np.ndarray] = {"time": self.time}
        columns.update(zip(POSITION, self.position.T))
        if self.rotational:
            columns.update(zip(QUATERNION, self.orientation.T))
        columns.update(zip(FORCE, self.wrench[:, :3].T))
        if self.torques:
            columns.update(zip(TORQUE, self.wrench[:, 3:].T))
        columns["phase"] = self.phase
        columns.update(zip(COMMANDED, self.commanded.T))
        columns["true_phase"] = self.true_phase
        columns.update((f"p_{k}", column) for k, column in enumerate(self.probabilities.T))
        return pd.DataFrame(columns)

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write :meth:`to_dataframe` to ``.csv`` (full float precision) or ``.parquet``.

        Through :func:`phasemodels.files.write_atomically`: never a half-written file, and
        without ``overwrite`` an existing ``path`` raises :class:`phasemodels.files.OutputExistsError`.
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".csv", ".parquet"):
            raise ValueError(f"{path}: unknown extension {path.suffix!r}; expected .csv or .parquet")
        frame = self.to_dataframe()

        def write(temporary: Path) -> None:
            frame.to_csv(temporary, index=False) if suffix == ".csv" else frame.to_parquet(temporary, index=False)

        return write_atomically(path, write, overwrite=overwrite)


class Sequencer:
    """Reproduce a task online: phase filter + impedance primitives on a backend.

    Args:
        model: a fitted model with the :class:`inference.OnlineModel` protocol and
            ``state_names``/``wrench_names`` (an :class:`phasemodels.InputDrivenARHMM`).
        primitives: one :class:`ImpedancePrimitive` per phase, indexed by phase.
        backend: the robot (:class:`robot.backend.Backend`); ``None`` when the sequencer
            is only stepped by :func:`robot.sim.batch.run_batch`.
        limits: the :class:`SafetyLimits`.
        phase_order: the phases in task order; default from the primitives'
            ``info["order_time"]`` (phases without one last), else ``0..K-1``.
        orientation_reference: ``(4,)`` quaternion the rotation chart is relative to;
            default the model's ``orientation_reference`` if it has one, else the
            first reading's orientation.
        switch_time_constant: ``tau`` of the smooth switch, s.
        max_lead: how far (m) the setpoint may run ahead of the tool (:class:`PrimitiveExecutor`).
        success_hold: seconds ``backend.success()`` must hold before the run ends.
        confirm_ticks, backward_confidence, backward_ticks, dwell_ticks: the decision
            rule (:class:`PhaseDecider`).
        static_timeout: a static phase ends after this many times its demonstrated
            duration (the control period is the backend's, 10 ms without one).
        goal: ``(3,)`` where the demonstrations ended (a model file's ``extras["goal"]``),
            or ``None``; with ``goal_tolerance``, ``rest_speed`` and ``rest_time`` it
            defines the end of the last phase (:meth:`finished`).
        fast_filter: use :class:`robot.fast_filter.FastPhaseFilter` (the same numbers
            as :class:`inference.PhaseFilter`, tested to 1e-10, several times faster)
            when the model is one it knows; otherwise, or when false, the torch filter.
    """

    def __init__(
        self,
        model,
        primitives: Sequence[ImpedancePrimitive],
        backend: Backend | None,
        limits: SafetyLimits | None = None,
        phase_order: Sequence[int] | None = None,
        *,
        orientation_reference=None,
        switch_time_constant: float = 0.05,
        max_lead: float = 0.03,
        success_hold: float = 0.1,
        confirm_ticks: int = 3,
        backward_confidence: float = 0.99,
        backward_ticks: int = 20,
        dwell_ticks: int = 20,
        static_timeout: float = 2.0,
        fast_filter: bool = True,
        goal=None,
        goal_tolerance: float = 0.002,
        rest_speed: float = 0.005,
        rest_time: float = 0.1,
    ):
        num_phases = model.n_phases
        if len(primitives) != num_phases:
            raise ValueError(f"primitives: got {len(primitives)} for a model with {num_phases} phases")
        state_names, wrench_names = tuple(model.state_names or ()), tuple(model.wrench_names or ())
        if state_names not in (POSITION, POSITION + ("rx", "ry", "rz")):
            raise ValueError(f"model state {state_names}: the sequencer drives x, y, z [, rx, ry, rz] states")
        if wrench_names not in (FORCE, FORCE + TORQUE):
            raise ValueError(f"model wrench {wrench_names}: the sequencer reads fx, fy, fz [, tx, ty, tz]")
        self.rotational = len(state_names) == 6
        if any(primitive.rotational != self.rotational for primitive in primitives):
            raise ValueError("primitives: their state layout (rotational or not) differs from the model's")
        if phase_order is None:
            phase_order = default_phase_order(primitives)
        self.model = model
        self.primitives = list(primitives)
        self.backend = backend
        self.limits = limits or SafetyLimits()
        self.wrench_dim = len(wrench_names)
        self.success_hold = float(success_hold)
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64)
        if self.goal is not None and (self.goal.shape != (3,) or not np.all(np.isfinite(self.goal))):
            raise ValueError(f"goal must be a finite (3,) position, got {goal!r}")
        self.goal_tolerance, self.rest_speed, self.rest_time = float(goal_tolerance), float(rest_speed), float(rest_time)
        self._stop_request: str | None = None
        period = float(getattr(backend, "control_period", 0.01))
        timeouts = [
            _static_timeout_ticks(primitive, static_timeout, period) for primitive in self.primitives
        ]
        self.decider = PhaseDecider(phase_order, confirm_ticks, backward_confidence, backward_ticks, dwell_ticks, timeouts)
        self.executor = PrimitiveExecutor(self.primitives, switch_time_constant, max_lead)
        self.filter = _phase_filter(model, fast_filter)
        reference = orientation_reference if orientation_reference is not None else getattr(model, "orientation_reference", None)
        self._given_reference = None if reference is None else _reference_rotation(reference)
        self.reset()

    def model_state(self, reading: RobotReading) -> np.ndarray:
        """``(m,)`` the reading's state in the model's layout."""
        if not self.rotational:
            return np.asarray(reading.position, dtype=np.float64)
        if self._reference is None:
            self._reference = _reference_rotation(reading.orientation)
        chart = (Rotation.from_quat(reading.orientation) * self._reference.inv()).as_rotvec()
        return np.concatenate([reading.position, chart])

    def reset(self) -> None:
        """Forget the run so far: a fresh filter, decision, executor and log."""
        self.filter.reset()
        decider = self.decider
        self.decider = PhaseDecider(
            decider.order, decider.confirm_ticks, decider.backward_confidence, decider.backward_ticks,
            decider.dwell_ticks, decider.timeout_ticks,
        )
        self.executor = PrimitiveExecutor(self.primitives, self.executor.time_constant, self.executor.max_lead)
        self._rows: dict[str, list] = {key: [] for key in _LOG_KEYS}
        self._previous: RobotReading | None = None  # the last plausible reading
        self._limit_stop: tuple[Ending, str] | None = None  # the limit that ended the run
        self._held_at: int | None = None  # the number of ticks logged at the last tick the backend held
        self._start_time: float | None = None
        self._success_since: float | None = None
        self._reference = self._given_reference
        self._forces: list[float] = []

    def control(self, reading: RobotReading, period: float) -> tuple[np.ndarray, str | None]:
        """One tick of the controller: the command ``(6,)`` for ``reading`` and a stop reason.

        First the reading's plausibility (:meth:`SafetyLimits.implausible`): an implausible
        reading gets a zero command and is not shown to the filter. Then the filter, the
        phase decision, the run limits, and the primitive's step (the command is zero
        once a limit is broken, and while the backend's ``commanding`` is false). Every tick is logged. The reason is a limit's sentence,
        or ``None`` to go on.
        """
        implausible = self.limits.implausible(reading, self._previous, period)
        wrench = np.asarray(reading.wrench, dtype=np.float64)
        position = np.asarray(reading.position, dtype=np.float64)
        if implausible:
            self._limit_stop = (Ending.SAFETY, implausible)
            rows = self._rows
            k = self.model.n_phases
            probabilities = rows["probabilities"][-1] if rows["probabilities"] else np.full(k, 1.0 / k)
            self._log_row(reading, position, wrench, np.zeros(6), self.decider.phase, probabilities)
            return np.zeros(6), implausible
        self._previous = reading
        start_time = self._start_time = reading.time if self._start_time is None else self._start_time
        state = self.model_state(reading)
        probabilities = self.filter.update(state, wrench[: self.wrench_dim])
        if torch.is_tensor(probabilities):
            probabilities = probabilities.detach().cpu().numpy()
        phase = self.decider.decide(probabilities)
        if phase != self.executor.active:
            self.executor.switch(phase, state)
        self._forces.append(float(np.linalg.norm(wrench[:3])))
        window = self._forces[-max(1, int(round(self.limits.force_window / period))):]
        self._limit_stop = self.limits.violation(reading.time - start_time, sum(window) / len(window))
        violation = None if self._limit_stop is None else self._limit_stop[1]
        # A backend that will hold whatever it is sent (FRI out of command mode, or its link degraded)
        # gets a zero wrench, and the primitive does not advance meanwhile: its setpoint would run
        # ahead of a tool nobody pushes, and the stretched spring would push hard once the link is back.
        held = not getattr(self.backend, "commanding", True)
        command = np.zeros(6) if violation or held else self.executor.step(state, period)
        self._log_row(reading, position, wrench, command, phase, probabilities)
        if held:
            self._held_at = len(self._rows["time"])
        return command, violation

    def _log_row(self, reading: RobotReading, position, wrench, command, phase: int, probabilities) -> None:
        rows = self._rows
        rows["time"].append(reading.time)
        rows["position"].append(position)
        rows["orientation"].append(np.asarray(reading.orientation, dtype=np.float64))
        rows["wrench"].append(wrench)
        rows["commanded"].append(command)
        rows["phase"].append(phase)
        rows["probabilities"].append(probabilities)
        rows["true_phase"].append(-1 if reading.phase is None else int(reading.phase))

    def finished(self, period: float) -> str | None:
        """Whether the task's last phase has ended, as a sentence, or ``None``.

        The last phase in the order must be active, and either

        * the tool has reached where the demonstrations ended: its position, projected on
          the last primitive's direction of motion, lies at most ``goal_tolerance`` before
          ``goal``'s (a moving primitive and a known ``goal``; a primitive has a constant
          speed, so it would carry the tool on past the demonstrations' end), or
        * the phase has been active for its demonstrated duration (``info["duration"]``,
          when known) and past its dwell, and the tool has come to rest: it moved less than
          ``rest_speed`` x ``rest_time`` over the last ``rest_time`` s while the backend
          passed the primitive on (a task ending against a stop; a tool that rests because
          the link held it has not ended its phase).
        """
        order, decider = self.decider.order, self.decider
        positions = self._rows["position"]
        if decider.phase != order[-1] or not positions:
            return None
        primitive = self.primitives[decider.phase]
        position = positions[-1]
        if self.goal is not None and primitive.speed > 0:
            if float(np.dot(primitive.direction, position - self.goal)) >= -self.goal_tolerance:
                return "last phase ended: reached the demonstrations' end"
        active = decider.ticks_in_phase * period
        duration = primitive.info.get("duration") or 0.0
        rest_ticks = max(1, int(math.ceil(self.rest_time / period)))
        pushed = self._held_at is None or len(positions) - self._held_at >= rest_ticks
        if pushed and active >= duration and decider.ticks_in_phase > decider.dwell_ticks and len(positions) > rest_ticks:
            if float(np.linalg.norm(position - positions[-1 - rest_ticks])) <= self.rest_speed * self.rest_time:
                return "last phase ended: the tool came to rest"
        return None

    def stop(self, reason: str = "stopped") -> None:
        """End the run at the next tick (and wake a backend blocked in ``tick``); signal-safe."""
        self._stop_request = reason
        stop_backend = getattr(self.backend, "stop", None)
        if callable(stop_backend):
            stop_backend()

    def succeeded(self, time: float, success: bool) -> bool:
        """Whether the task has ended: ``success`` has held for :attr:`success_hold` s at ``time``."""
        if not success:
            return False
        self._success_since = time if self._success_since is None else self._success_since
        return time - self._success_since >= self.success_hold - 1e-9

    def log(self, stop_reason: str, success: bool | None, ending: Ending | None = None) -> RunLog:
        """The :class:`RunLog` of the ticks so far.

        ``ending`` defaults to ``GOAL`` for ``"success"``, to the kind of the limit that
        :meth:`control` reported when ``stop_reason`` is its sentence, else ``ENDED``.
        """
        if ending is None:
            if stop_reason == "success":
                ending = Ending.GOAL
            elif self._limit_stop is not None and self._limit_stop[1] == stop_reason:
                ending = self._limit_stop[0]
            else:
                ending = Ending.ENDED
        k = self.model.n_phases
        empty = {"position": (0, 3), "orientation": (0, 4), "wrench": (0, 6), "commanded": (0, 6), "probabilities": (0, k)}
        arrays = {key: np.asarray(values) if values else np.zeros(empty.get(key, (0,))) for key, values in self._rows.items()}
        return RunLog(
            time=arrays["time"].astype(np.float64),
            position=arrays["position"],
            orientation=arrays["orientation"],
            wrench=arrays["wrench"],
            commanded=arrays["commanded"],
            phase=arrays["phase"].astype(np.int64),
            probabilities=arrays["probabilities"],
            true_phase=arrays["true_phase"].astype(np.int64),
            rotational=self.rotational,
            torques=self.wrench_dim == 6,
            stop_reason=stop_reason,
            success=success,
            info={"phase_order": list(self.decider.order)},
            ending=ending,
        )

    def run(self) -> RunLog:
        """Drive the backend until success (or the last phase's end), a limit, a stop, or its end.

        Returns the :class:`RunLog`. Whatever happens (an exception in :meth:`control`
        included), the last command sent is a zero wrench. A :meth:`stop` before or
        during the run ends it at the next tick. Torch runs single-threaded meanwhile
        (restored afterwards): the filter's tensors are tiny, and waking a second OpenMP
        thread costs milliseconds on a loaded machine.
        """
        backend = self.backend
        period = float(backend.control_period)
        has_success = callable(getattr(backend, "success", None))
        self.reset()
        ending: tuple[Ending, str] | None = None
        try:
            with single_threaded_torch():
                while self._stop_request is None and backend.tick():
                    reading = backend.read()
                    command, violation = self.control(reading, period)
                    backend.send(command)
                    if violation:
                        ending = self._limit_stop
                        break
                    if has_success and self.succeeded(reading.time, backend.success()):
                        ending = (Ending.GOAL, "success")
                        break
                    finished = None if has_success else self.finished(period)
                    if finished:
                        ending = (Ending.LAST_PHASE, finished)
                        break
        finally:
            backend.send(np.zeros(6))
        if ending is None and self._stop_request is not None:
            ending = (Ending.STOPPED, self._stop_request)
        if ending is None:
            ending = getattr(backend, "ending", None) or (Ending.ENDED, "backend ended")
        return self.log(ending[1], bool(backend.success()) if has_success else None, ending[0])


@contextmanager
def single_threaded_torch():
    """Run torch with one intra-op thread inside the block, then restore the count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def default_phase_order(primitives: Sequence[ImpedancePrimitive]) -> list[int]:
    """Phases sorted by ``info["order_time"]`` (missing or ``None`` last, ties by index)."""
    def key(index: int) -> tuple[float, int]:
        value = primitives[index].info.get("order_time")
        return (math.inf if value is None else float(value), index)

    return sorted(range(len(primitives)), key=key)


def _phase_filter(model, fast: bool):
    """The fast numpy filter when asked for and the model is one it knows, else the torch one."""
    if fast:
        try:
            return FastPhaseFilter(model)
        except (ValueError, AttributeError, ImportError):
            pass
    return inference.PhaseFilter(model)


def _static_timeout_ticks(primitive: ImpedancePrimitive, factor: float, period: float) -> int | None:
    """Ticks after which a static primitive's phase gives way, or ``None`` for a moving one."""
    duration = primitive.info.get("duration")
    if primitive.speed > 0 or primitive.angular_speed > 0 or duration is None:
        return None
    return max(1, int(math.ceil(factor * duration / period)))


def _reference_rotation(quaternion) -> Rotation:
    quaternion = np.asarray(quaternion, dtype=np.float64)
    if quaternion.shape != (4,) or not np.all(np.isfinite(quaternion)) or abs(np.linalg.norm(quaternion) - 1) > 1e-3:
        raise ValueError(f"orientation_reference must be a unit quaternion (qx, qy, qz, qw), got {quaternion!r}")
    return Rotation.from_quat(quaternion)
