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

* ``j`` comes later in the order than ``c`` and has been the argmax for
  ``confirm_ticks`` consecutive ticks (skipping phases is allowed), or
* ``j`` comes earlier and its probability has been at least ``backward_confidence``
  for ``backward_ticks`` consecutive ticks (the model says so with high confidence).

The first tick starts in the argmax phase. The controller acts on the predictive
probabilities, never on the filtered ones: the step about to happen has no
observation yet.

A run ends cleanly (zero wrench sent, reason recorded) on a safety limit, when the
backend ends, or when ``backend.success()`` has held for ``success_hold`` seconds.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

import inference

from robot.backend import Backend, RobotReading
from robot.primitives import ImpedancePrimitive, PrimitiveExecutor
from robot.safety import SafetyLimits

__all__ = ["PhaseDecider", "RunLog", "Sequencer"]

POSITION = ("x", "y", "z")
QUATERNION = ("qx", "qy", "qz", "qw")
FORCE = ("fx", "fy", "fz")
TORQUE = ("tx", "ty", "tz")
COMMANDED = tuple(f"commanded_{name}" for name in FORCE + TORQUE)


class PhaseDecider:
    """The monotone phase decision rule of the module docstring.

    Args:
        order: the phases in their task order (a permutation of ``0..K-1``).
        confirm_ticks: ticks a later phase must stay the argmax.
        backward_confidence: probability an earlier phase needs to be switched back to.
        backward_ticks: ticks it must keep that probability.
    """

    def __init__(self, order: Sequence[int], confirm_ticks: int = 3, backward_confidence: float = 0.99, backward_ticks: int = 20):
        order = [int(phase) for phase in order]
        if sorted(order) != list(range(len(order))):
            raise ValueError(f"phase_order must be a permutation of 0..{len(order) - 1}, got {order}")
        if confirm_ticks < 1 or backward_ticks < 1:
            raise ValueError("confirm_ticks and backward_ticks must be at least 1")
        if not 0.5 < backward_confidence <= 1.0:
            raise ValueError(f"backward_confidence must lie in (0.5, 1], got {backward_confidence}")
        self.order = order
        self.rank = np.empty(len(order), dtype=np.int64)
        self.rank[order] = np.arange(len(order))
        self.confirm_ticks, self.backward_confidence, self.backward_ticks = confirm_ticks, backward_confidence, backward_ticks
        self.phase: int | None = None
        self._candidate = -1
        self._streak = 0

    def decide(self, probabilities: np.ndarray) -> int:
        """The phase to run now, given the predictive probabilities ``(K,)``."""
        best = int(np.argmax(probabilities))
        if self.phase is None:
            self.phase = best
            return best
        if best == self.phase:
            self._candidate, self._streak = -1, 0
            return self.phase
        forward = self.rank[best] > self.rank[self.phase]
        counts = forward or probabilities[best] >= self.backward_confidence
        if counts and best == self._candidate:
            self._streak += 1
        elif counts:
            self._candidate, self._streak = best, 1
        else:
            self._candidate, self._streak = -1, 0
        if self._streak >= (self.confirm_ticks if forward else self.backward_ticks):
            self.phase = best
            self._candidate, self._streak = -1, 0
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
        """Write :meth:`to_dataframe` to ``.csv`` (full float precision) or ``.parquet``."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".csv", ".parquet"):
            raise ValueError(f"{path}: unknown extension {path.suffix!r}; expected .csv or .parquet")
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists already; pass overwrite=True to replace it")
        if not path.parent.is_dir():
            raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
        frame = self.to_dataframe()
        temporary = path.parent / f".{path.name}.tmp"
        try:
            frame.to_csv(temporary, index=False) if suffix == ".csv" else frame.to_parquet(temporary, index=False)
            os.replace(temporary, path)
        except BaseException:
            temporary.unlink(missing_ok=True)
            raise
        return path


class Sequencer:
    """Reproduce a task online: phase filter + impedance primitives on a backend.

    Args:
        model: a fitted model with the :class:`inference.OnlineModel` protocol and
            ``state_names``/``wrench_names`` (an :class:`phasemodels.InputDrivenARHMM`).
        primitives: one :class:`ImpedancePrimitive` per phase, indexed by phase.
        backend: the robot (:class:`robot.backend.Backend`).
        limits: the :class:`SafetyLimits`.
        phase_order: the phases in task order; default from the primitives'
            ``info["order_time"]`` (phases without one last), else ``0..K-1``.
        orientation_reference: ``(4,)`` quaternion the rotation chart is relative to;
            default the model's ``orientation_reference`` if it has one, else the
            first reading's orientation.
        switch_time_constant: ``tau`` of the smooth switch, s.
        success_hold: seconds ``backend.success()`` must hold before the run ends.
        confirm_ticks, backward_confidence, backward_ticks: the decision rule.
    """

    def __init__(
        self,
        model,
        primitives: Sequence[ImpedancePrimitive],
        backend: Backend,
        limits: SafetyLimits | None = None,
        phase_order: Sequence[int] | None = None,
        *,
        orientation_reference=None,
        switch_time_constant: float = 0.05,
        success_hold: float = 0.1,
        confirm_ticks: int = 3,
        backward_confidence: float = 0.99,
        backward_ticks: int = 20,
    ):
        num_phases = model.num_states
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
        self.decider = PhaseDecider(phase_order, confirm_ticks, backward_confidence, backward_ticks)
        self.executor = PrimitiveExecutor(self.primitives, switch_time_constant)
        self.filter = inference.PhaseFilter(model)
        reference = orientation_reference if orientation_reference is not None else getattr(model, "orientation_reference", None)
        self._reference = None if reference is None else _reference_rotation(reference)

    def model_state(self, reading: RobotReading) -> np.ndarray:
        """``(m,)`` the reading's state in the model's layout."""
        if not self.rotational:
            return np.asarray(reading.position, dtype=np.float64)
        if self._reference is None:
            self._reference = _reference_rotation(reading.orientation)
        chart = (Rotation.from_quat(reading.orientation) * self._reference.inv()).as_rotvec()
        return np.concatenate([reading.position, chart])

    def run(self) -> RunLog:
        """Drive the backend until success, a limit, or its end; returns the :class:`RunLog`."""
        backend, limits = self.backend, self.limits
        period = float(backend.control_period)
        has_success = callable(getattr(backend, "success", None))
        rows: dict[str, list] = {key: [] for key in ("time", "position", "orientation", "wrench", "commanded", "phase", "probabilities", "true_phase")}
        previous_position = None
        start_time = None
        success_since = None
        reason = "backend ended"
        while backend.tick():
            reading = backend.read()
            start_time = reading.time if start_time is None else start_time
            elapsed = reading.time - start_time
            state = self.model_state(reading)
            wrench = np.asarray(reading.wrench, dtype=np.float64)
            probabilities = self.filter.update(state, wrench[: self.wrench_dim]).detach().cpu().numpy()
            phase = self.decider.decide(probabilities)
            if phase != self.executor.active:
                self.executor.switch(phase, state)
            position = np.asarray(reading.position, dtype=np.float64)
            speed = 0.0 if previous_position is None else float(np.linalg.norm(position - previous_position)) / period
            previous_position = position
            violation = limits.violation(elapsed, position, wrench[:3], speed)
            command = np.zeros(6) if violation else self.executor.step(state, period)
            backend.send(command)
            rows["time"].append(reading.time)
            rows["position"].append(position)
            rows["orientation"].append(np.asarray(reading.orientation, dtype=np.float64))
            rows["wrench"].append(wrench)
            rows["commanded"].append(command)
            rows["phase"].append(phase)
            rows["probabilities"].append(probabilities)
            rows["true_phase"].append(-1 if reading.phase is None else int(reading.phase))
            if violation:
                reason = violation
                break
            if has_success and backend.success():
                success_since = reading.time if success_since is None else success_since
                if reading.time - success_since >= self.success_hold - 1e-9:
                    reason = "success"
                    backend.send(np.zeros(6))
                    break
        else:
            backend.send(np.zeros(6))
        k = self.model.num_states
        empty = {"position": (0, 3), "orientation": (0, 4), "wrench": (0, 6), "commanded": (0, 6), "probabilities": (0, k)}
        arrays = {key: np.asarray(values) if values else np.zeros(empty.get(key, (0,))) for key, values in rows.items()}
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
            stop_reason=reason,
            success=bool(backend.success()) if has_success else None,
            info={"phase_order": list(self.decider.order)},
        )


def default_phase_order(primitives: Sequence[ImpedancePrimitive]) -> list[int]:
    """Phases sorted by ``info["order_time"]`` (missing or ``None`` last, ties by index)."""
    def key(index: int) -> tuple[float, int]:
        value = primitives[index].info.get("order_time")
        return (math.inf if value is None else float(value), index)

    return sorted(range(len(primitives)), key=key)


def _reference_rotation(quaternion) -> Rotation:
    quaternion = np.asarray(quaternion, dtype=np.float64)
    if quaternion.shape != (4,) or not np.all(np.isfinite(quaternion)) or abs(np.linalg.norm(quaternion) - 1) > 1e-3:
        raise ValueError(f"orientation_reference must be a unit quaternion (qx, qy, qz, qw), got {quaternion!r}")
    return Rotation.from_quat(quaternion)
