"""Cartesian impedance primitives (Suomalainen & Kyrki) and smooth switching between them.

A primitive is the control law of one phase,

    F = K (x* - x),             x*_t = x*_{t-1} + v_d * v * dt
    T = K_rot (beta* - beta),   beta*_t = beta*_{t-1} + w_d * w * dt   (rotational states)

with ``K = k_s (I - sum_c c c^T)`` over the compliant axes ``c`` (stiffness 0 there).
A phase's setpoint starts where its spring exerts the phase's ``preload`` (the
contact force the demonstrator kept up, on the stiff axes): without it a phase
that slides along a surface starts with no normal load and the tool drifts off.
``x`` is the tool position and ``beta`` the rotation-vector chart of the orientation
relative to the model's orientation reference (:mod:`phasemodels.orientation`), so a
state is ``(3,)`` or ``(6,)`` in the model's layout. The law is a pure function of
state and setpoint, in the torchcontrol style: :meth:`ImpedancePrimitive.forward`
gives the wrench, :meth:`ImpedancePrimitive.advance` moves the setpoint. The
command is the additional Cartesian wrench ``(6,)`` ``(fx, fy, fz, tx, ty, tz)``;
damping and gravity belong to the robot's own controller (FRI with ``k_FRI = 0``).

:class:`PrimitiveExecutor` runs a sequence of primitives. At a switch the new
primitive's setpoint starts at the measured state, and the commanded setpoint and
gains move to the new ones smoothly, as panda-py's ``_updateFilter`` does: the
commanded value is the target plus an offset that decays by ``exp(-dt / tau)``
every tick. (Decaying the offset, rather than low-passing the moving target
itself, leaves no lag behind a setpoint that advances at the primitive's speed.)

Everything here is numpy float64: one tick costs a few microseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "ImpedancePrimitive",
    "PrimitiveExecutor",
    "compliant_stiffness",
    "primitives_from_dict",
    "primitives_to_dict",
]

DICT_FORMAT = "phasemodels-impedance-primitives"
DICT_VERSION = 1


def compliant_stiffness(stiffness: float, compliant_axes: np.ndarray) -> np.ndarray:
    """``(3, 3)`` ``k_s (I - sum_c c c^T)`` for orthonormal ``compliant_axes (q, 3)``."""
    axes = np.asarray(compliant_axes, dtype=np.float64).reshape(-1, 3)
    return float(stiffness) * (np.eye(3) - axes.T @ axes)


def _unit(vector, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"{name} must be 3 finite numbers, got {vector!r}")
    norm = np.linalg.norm(vector)
    if norm == 0.0:
        return vector
    if abs(norm - 1.0) > 1e-6:
        raise ValueError(f"{name} must be a unit vector (or zero), got norm {norm:.6g}")
    return vector / norm


def _axes(axes, name: str) -> np.ndarray:
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3) if np.size(axes) else np.zeros((0, 3))
    if axes.shape[0] > 3 or not np.all(np.isfinite(axes)):
        raise ValueError(f"{name} must be at most 3 finite axes of shape (q, 3), got {axes!r}")
    if not np.allclose(axes @ axes.T, np.eye(axes.shape[0]), atol=1e-6):
        raise ValueError(f"{name} must be orthonormal")
    return axes


@dataclass(frozen=True, eq=False)
class ImpedancePrimitive:
    """The impedance law of one phase (see the module docstring).

    Attributes:
        direction: ``(3,)`` unit desired direction ``v_d`` (zero: the setpoint stays).
        speed: ``v`` in m/s (non-negative).
        stiffness: ``k_s`` in N/m on the non-compliant axes.
        compliant_axes: ``(q, 3)`` orthonormal axes with stiffness 0 (``q`` in 0..3).
        angular_direction: ``(3,)`` unit desired angular direction ``w_d`` (zero: hold).
        angular_speed: ``w`` in rad/s.
        rotational_stiffness: ``k_rot`` in N m/rad on the non-compliant rotation axes.
        rotational_compliant_axes: ``(q, 3)`` rotation axes with stiffness 0.
        rotational: whether the state carries a rotation chart (``(6,)`` states).
        preload: ``(3,)`` force in N the spring exerts when the phase begins: the
            setpoint starts at ``x + K^+ preload`` (``K^+`` the pseudo-inverse, so only
            the stiff part counts), not at ``x`` itself.
        phase: the model phase this primitive belongs to (``-1``: unknown).
        info: JSON-able facts about how it was learned (sample counts, BIC, ...).
    """

    direction: np.ndarray
    speed: float
    stiffness: float
    compliant_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    angular_direction: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_speed: float = 0.0
    rotational_stiffness: float = 0.0
    rotational_compliant_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rotational: bool = False
    preload: np.ndarray = field(default_factory=lambda: np.zeros(3))
    phase: int = -1
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("direction", _unit(self.direction, "direction"))
        set_("angular_direction", _unit(self.angular_direction, "angular_direction"))
        set_("compliant_axes", _axes(self.compliant_axes, "compliant_axes"))
        set_("rotational_compliant_axes", _axes(self.rotational_compliant_axes, "rotational_compliant_axes"))
        for name in ("speed", "stiffness", "angular_speed", "rotational_stiffness"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite non-negative number, got {getattr(self, name)!r}")
            set_(name, value)
        set_("rotational", bool(self.rotational))
        preload = np.asarray(self.preload, dtype=np.float64)
        if preload.shape != (3,) or not np.all(np.isfinite(preload)):
            raise ValueError(f"preload must be 3 finite numbers, got {self.preload!r}")
        set_("phase", int(self.phase))
        translational = compliant_stiffness(self.stiffness, self.compliant_axes)
        rotational = compliant_stiffness(self.rotational_stiffness, self.rotational_compliant_axes)
        gain = np.zeros((6, 6))
        gain[:3, :3] = translational
        gain[3:, 3:] = rotational
        rate = np.concatenate([self.direction * self.speed, self.angular_direction * self.angular_speed])
        set_("_gain", gain)
        set_("_rate", rate if self.rotational else rate[:3])
        start_offset = np.zeros(6)
        start_offset[:3] = np.linalg.pinv(translational) @ preload
        set_("preload", (translational @ start_offset[:3]) if self.stiffness > 0 else np.zeros(3))
        set_("_start_offset", start_offset if self.rotational else start_offset[:3])

    @property
    def state_dim(self) -> int:
        """3 for position states, 6 with the rotation chart."""
        return 6 if self.rotational else 3

    @property
    def gain(self) -> np.ndarray:
        """``(6, 6)`` block-diagonal stiffness ``diag(K, K_rot)`` (a copy)."""
        return self._gain.copy()

    @property
    def velocity(self) -> np.ndarray:
        """``(m,)`` setpoint velocity ``[v_d v, w_d w]`` (``m`` = :attr:`state_dim`)."""
        return self._rate.copy()

    def start(self, state: np.ndarray) -> np.ndarray:
        """The setpoint ``(m,)`` with which the phase begins at ``state``: ``x + K^+ preload``."""
        return np.asarray(state, dtype=np.float64) + self._start_offset

    def forward(self, state: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
        """Commanded wrench ``(6,)`` for ``state`` and ``setpoint``, both ``(m,)``."""
        return wrench_of(self._gain, state, setpoint)

    def advance(self, setpoint: np.ndarray, dt: float) -> np.ndarray:
        """The setpoint ``(m,)`` one period ``dt`` later (a new array)."""
        return setpoint + self._rate * dt

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (lists of floats)."""
        return {
            "phase": self.phase,
            "rotational": self.rotational,
            "direction": self.direction.tolist(),
            "speed": self.speed,
            "stiffness": self.stiffness,
            "compliant_axes": self.compliant_axes.tolist(),
            "angular_direction": self.angular_direction.tolist(),
            "angular_speed": self.angular_speed,
            "rotational_stiffness": self.rotational_stiffness,
            "rotational_compliant_axes": self.rotational_compliant_axes.tolist(),
            "preload": self.preload.tolist(),
            "info": dict(self.info),
        }

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "ImpedancePrimitive":
        """Inverse of :meth:`to_dict`; raises ValueError naming a missing or bad entry."""
        required = ("direction", "speed", "stiffness")
        missing = [name for name in required if name not in values]
        if missing:
            raise ValueError(f"impedance primitive: missing entries {missing}")
        known = {
            "direction", "speed", "stiffness", "compliant_axes", "angular_direction", "angular_speed",
            "rotational_stiffness", "rotational_compliant_axes", "rotational", "preload", "phase", "info",
        }
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"impedance primitive: unknown entries {unknown}")
        options = dict(values)
        for name in ("compliant_axes", "rotational_compliant_axes"):
            if name in options:
                options[name] = np.asarray(options[name], dtype=np.float64).reshape(-1, 3)
        return cls(**options)


def wrench_of(gain: np.ndarray, state: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
    """``(6,)`` wrench ``gain[:, :m] (setpoint - state)`` for a ``(6, 6)`` gain and ``(m,)`` states."""
    error = setpoint - state
    return gain[:, : error.shape[0]] @ error


def primitives_to_dict(primitives: Sequence[ImpedancePrimitive]) -> dict[str, Any]:
    """A JSON-able dict of primitives, for ``extras["primitives"]`` of a model file."""
    return {
        "format": DICT_FORMAT,
        "version": DICT_VERSION,
        "primitives": [primitive.to_dict() for primitive in primitives],
    }


def primitives_from_dict(values: Mapping[str, Any]) -> list[ImpedancePrimitive]:
    """Inverse of :func:`primitives_to_dict`; raises ValueError on another format or version."""
    if not isinstance(values, Mapping) or values.get("format") != DICT_FORMAT:
        raise ValueError(f"primitives: expected a dict with format {DICT_FORMAT!r}")
    if values.get("version") != DICT_VERSION:
        raise ValueError(f"primitives: unknown version {values.get('version')!r}; this library reads {DICT_VERSION}")
    return [ImpedancePrimitive.from_dict(item) for item in values.get("primitives", [])]


class PrimitiveExecutor:
    """Steps one primitive of a list at a time, switching gains and setpoints smoothly.

    The setpoint is kept at most ``max_lead`` ahead of the measured state along the
    primitive's direction (``max_angular_lead`` for rotation): when the environment
    stops the tool, the spring force stops growing at about ``k_s max_lead`` instead of
    rising without bound until the next phase is detected. (Not in the papers; a
    safety margin for a late switch.)

    Args:
        primitives: the primitives, indexed by phase.
        time_constant: ``tau`` in s of the exponential approach to a new primitive's
            gains and setpoint (0: switch at once).
        max_lead: m, ``inf`` for none; max_angular_lead: rad.
    """

    def __init__(
        self,
        primitives: Sequence[ImpedancePrimitive],
        time_constant: float = 0.05,
        max_lead: float = 0.03,
        max_angular_lead: float = 0.3,
    ):
        if not primitives:
            raise ValueError("primitives: need at least one primitive")
        dims = {primitive.state_dim for primitive in primitives}
        if len(dims) != 1:
            raise ValueError("primitives: all primitives must have the same state layout (rotational or not)")
        if not (math.isfinite(time_constant) and time_constant >= 0.0):
            raise ValueError(f"time_constant must be a finite non-negative number, got {time_constant!r}")
        for name, value in (("max_lead", max_lead), ("max_angular_lead", max_angular_lead)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.primitives = list(primitives)
        self.time_constant = float(time_constant)
        self.max_lead, self.max_angular_lead = float(max_lead), float(max_angular_lead)
        self.state_dim = dims.pop()
        self.active: int | None = None
        self._target_setpoint = np.zeros(self.state_dim)
        self._setpoint_offset = np.zeros(self.state_dim)
        self._gain_offset = np.zeros((6, 6))

    @property
    def setpoint(self) -> np.ndarray:
        """``(m,)`` the commanded setpoint (target plus the decaying switch offset)."""
        return self._target_setpoint + self._setpoint_offset

    @property
    def gain(self) -> np.ndarray:
        """``(6, 6)`` the commanded stiffness."""
        return self.primitives[self.active]._gain + self._gain_offset

    def switch(self, index: int, state: np.ndarray) -> None:
        """Make primitive ``index`` active; its setpoint starts at ``primitive.start(state)``.

        The first call starts at once (setpoint = state, the primitive's gains). Later
        calls keep the commanded setpoint and gains continuous and let them decay
        towards the new primitive's.
        """
        if not 0 <= index < len(self.primitives):
            raise ValueError(f"index must lie in 0..{len(self.primitives) - 1}, got {index}")
        state = np.asarray(state, dtype=np.float64)
        if self.active is None:
            self._setpoint_offset = np.zeros(self.state_dim)
            self._gain_offset = np.zeros((6, 6))
        else:
            self._setpoint_offset = self.setpoint - self.primitives[index].start(state)
            self._gain_offset = self.gain - self.primitives[index]._gain
        self._target_setpoint = self.primitives[index].start(state)
        self.active = index

    def step(self, state: np.ndarray, dt: float) -> np.ndarray:
        """The command ``(6,)`` for ``state`` ``(m,)`` now; then advance by one period ``dt``."""
        if self.active is None:
            raise RuntimeError("no active primitive: call switch() first")
        primitive = self.primitives[self.active]
        command = wrench_of(primitive._gain + self._gain_offset, state, self._target_setpoint + self._setpoint_offset)
        self._target_setpoint = self._leash(primitive, primitive.advance(self._target_setpoint, dt), state)
        decay = math.exp(-dt / self.time_constant) if self.time_constant > 0 else 0.0
        self._setpoint_offset *= decay
        self._gain_offset *= decay
        return command

    def _leash(self, primitive: ImpedancePrimitive, setpoint: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``setpoint`` with its lead over ``state`` along the primitive's directions capped."""
        lead = float(primitive.direction @ (setpoint[:3] - state[:3]))
        if lead > self.max_lead:
            setpoint[:3] -= (lead - self.max_lead) * primitive.direction
        if primitive.rotational:
            angular_lead = float(primitive.angular_direction @ (setpoint[3:] - state[3:]))
            if angular_lead > self.max_angular_lead:
                setpoint[3:] -= (angular_lead - self.max_angular_lead) * primitive.angular_direction
        return setpoint
