"""The model's configuration: every structural option and hyperparameter, checked once, with named presets.

:class:`ModelConfig` is the one description of an :class:`~phasemodels.InputDrivenARHMM`
that every consumer reads: the model's constructor, the command line (whose model
flags are generated from :data:`OPTIONS`), the model file's header (which stores
:meth:`ModelConfig.to_dict`) and the loader. Each field declares its kind, range and
help text once; each rule between fields is checked once, in
:meth:`ModelConfig.__post_init__`.

Presets (:data:`PRESETS`):

* ``contact`` (the default everywhere): the model that makes the phases of contact
  tasks identifiable without task knowledge. A mirror axis needs task knowledge and
  stays opt-in (``mirror="x"``). Each option answers a property of demonstrations
  by hand:

  - ``wrench_observation``: free motion and each contact state differ in what the
    tool feels, which the paper's model only uses to drive the transitions;
  - ``wrench_min_std`` 0.2: a person's pressing force varies by about 20 % between
    demonstrations, which two training demonstrations do not show within a phase;
  - ``wrench_dof`` 4: a contact starts with an impact, one sample with two to four
    times the force of the contact that follows; under a Gaussian that sample takes
    a phase's sticking class for itself, and BIC pays for an extra phase;
  - ``ordered``: a task's phases follow each other;
  - ``sticking``: a hand pulls the tool along segments that start and end at rest,
    so each contact phase begins with a stick (:mod:`phasemodels.sticking`);
  - ``dynamics_order`` 2: the hand is a spring-damper, so the tool carries its
    velocity from step to step; first-order dynamics split a slide with a
    bell-shaped velocity into an accelerating and a decelerating phase;
  - ``ridge`` 1: a unit-information prior on the dynamics' standardised
    coefficients (each regressor's prior is worth one observation, the prior BIC's
    approximation of the evidence assumes). With 0.01, two demonstrations leave
    the position-dependent terms free along the directions they do not span, and
    the dynamics extrapolate to unseen start positions thousands of nats per step off.
* ``paper``: the seed paper's model exactly (first-order dynamics, softmax
  transitions driven by the wrench, no wrench term), for comparisons and ablations.

This module imports neither torch nor numpy, so the command line can build its
flags and check them before anything heavy is loaded.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

FEATURE_CHOICES = ("force", "state", "force+state", "none")
MIRROR_AXES = ("x", "y", "z")
# Bounds for sanity (also what a model file may describe): contact tasks have a handful of
# phases whose dynamics look back two or three samples; inference expands every phase into
# min_duration states, and 10,000 samples are 10 s at FRI's 1 kHz, longer than any phase
# a demonstration shows.
MAX_DYNAMICS_ORDER = 32
MAX_MIN_DURATION = 10_000


@dataclass(frozen=True)
class Option:
    """What one configuration field is: its kind, range, help text and where it is stored.

    Attributes:
        kind: ``"flag"`` (True/False), ``"count"`` (an integer from ``low`` to ``high``),
            ``"number"`` (a finite float above ``low``, or at least ``low`` when
            ``inclusive``), ``"choice"`` (one of ``choices``); ``optional`` also allows None.
        help: the command line's help text (the presets' values are appended).
        needs: a flag field this option only means something with; off, this option
            must be at its ``neutral`` value.
        neutral: this option's value when ``needs`` is off.
        stored: the model file header's entry: ``"options"``, ``"hyperparameters"`` or (the
            transition features, stored by name) ``"transition_features"``.
    """

    kind: str
    help: str
    low: float | None = None
    high: float | None = None
    inclusive: bool = True
    choices: tuple = ()
    optional: bool = False
    needs: str | None = None
    neutral: Any = None
    stored: str = "options"
    metavar: str | None = None

    def accepts(self, value: Any) -> bool:
        """Whether ``value`` is a value of this option."""
        if value is None:
            return self.optional
        if self.kind == "flag":
            return isinstance(value, bool)
        if self.kind == "choice":
            return isinstance(value, str) and value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if self.kind == "count" and int(value) != value:
            return False
        above = self.low is None or (value >= self.low if self.inclusive else value > self.low)
        return above and (self.high is None or value <= self.high)

    def expected(self) -> str:
        """What a value of this option is, in words."""
        if self.kind == "flag":
            text = "True or False"
        elif self.kind == "choice":
            text = "one of " + ", ".join(map(repr, self.choices))
        elif self.kind == "count":
            text = f"an integer from {self.low:g}" + (f" to {self.high:g}" if self.high is not None else " up")
        else:
            bound = "non-negative" if self.low == 0 and self.inclusive else "positive" if self.low == 0 else f"above {self.low:g}"
            text = f"a finite {bound} number"
        return text + (" or None" if self.optional else "")

    def coerce(self, value: Any) -> Any:
        """``value`` in this option's canonical type (counts as int, numbers as float)."""
        if value is None or self.kind in ("flag", "choice"):
            return value
        return int(value) if self.kind == "count" else float(value)


def _option(default: Any, **spec: Any) -> Any:
    return field(default=default, metadata={"option": Option(**spec)})


@dataclass(frozen=True)
class ModelConfig:
    """Every structural option and hyperparameter of the model; the defaults are the ``contact`` preset.

    Build one from a preset with :func:`resolve_config` (``resolve_config("paper", ordered=True)``)
    or :meth:`replace`. Invalid values and combinations raise ``ValueError`` naming the option.
    """

    transition_features: str | Callable = _option(
        "force", kind="choice", choices=FEATURE_CHOICES, stored="transition_features",
        help="what drives the phase transitions: the wrench, the state relative to the goal, both, or nothing",
    )
    wrench_observation: bool = _option(
        True, kind="flag", help="model the wrench per phase in contact coordinates (contact states become identifiable)"
    )
    wrench_min_std: float = _option(
        0.2, kind="number", low=0.0, needs="wrench_observation", neutral=0.0, metavar="STD",
        help="smallest spread of each phase's wrench in contact coordinates "
             "(0.2: the pressing force varies by about 20%% between demonstrations)",
    )
    wrench_dof: float | None = _option(
        4.0, kind="number", low=0.0, inclusive=False, optional=True, needs="wrench_observation", neutral=None,
        metavar="NU", help="degrees of freedom of a Student t in place of the wrench Gaussian ('none': the Gaussian), "
                           "so that a contact's impact sample does not widen its phase (4 is robust)",
    )
    mirror: str | None = _option(
        None, kind="choice", choices=MIRROR_AXES, optional=True,
        help="one phase for both sides of a chamfer symmetric about this axis through the goal (needs task knowledge)",
    )
    ordered: bool = _option(True, kind="flag", help="phases only move forward in their order")
    min_duration: int = _option(
        1, kind="count", low=1, high=MAX_MIN_DURATION, needs="ordered", neutral=1, metavar="STEPS",
        help="every phase lasts at least this many samples, except the last of a demonstration",
    )
    sticking: bool = _option(
        True, kind="flag",
        help="every phase may begin with the tool sticking (at rest, feeling its own wrench) and end with it at rest",
    )
    dynamics_order: int = _option(
        2, kind="count", low=1, high=MAX_DYNAMICS_ORDER, metavar="P",
        help="each step of a phase's dynamics depends on the P samples before it (2: also on the velocity it carries)",
    )
    l2: float = _option(
        1.0, kind="number", low=0.0, stored="hyperparameters", help="precision of the prior on the standardised transition weights"
    )
    ridge: float = _option(
        1.0, kind="number", low=0.0, inclusive=False, stored="hyperparameters",
        help="prior on the dynamics' standardised coefficients, in observations "
             "(1: a unit-information prior, which two demonstrations need to generalise)",
    )
    covariance_floor: float = _option(
        1e-6, kind="number", low=0.0, inclusive=False, stored="hyperparameters",
        help="inverse-Wishart floor of every covariance, relative to the data's variance",
    )
    init: str = _option(
        "auto", kind="choice", choices=("auto", "motion", "contact"),
        help="k-means features of the first M-step: motion (increments and wrench), contact "
             "(the wrench's contact coordinates) or auto (contact with a wrench term)",
    )

    def __post_init__(self) -> None:
        for name, option in OPTIONS.items():
            value = getattr(self, name)
            if name == "transition_features" and callable(value):
                continue  # a custom feature function (see phasemodels.features)
            if not option.accepts(value):
                raise ValueError(f"{name} must be {option.expected()}, not {value!r}")
            object.__setattr__(self, name, option.coerce(value))
        for name, option in OPTIONS.items():
            if option.needs and not getattr(self, option.needs) and getattr(self, name) != option.neutral:
                raise ValueError(f"{name}={getattr(self, name)!r} needs {option.needs}=True")

    def replace(self, **overrides: Any) -> "ModelConfig":
        """A copy with ``overrides``. Turning a flag off also resets the options that need it
        (``ordered=False`` sets ``min_duration`` to 1) unless they are overridden too."""
        unknown = sorted(set(overrides) - set(OPTIONS))
        if unknown:
            raise TypeError(f"unknown model option {unknown[0]!r}; the options are {', '.join(OPTIONS)}")
        changes = dict(overrides)
        for name, option in OPTIONS.items():
            if option.needs in overrides and not overrides[option.needs] and name not in overrides:
                changes[name] = option.neutral
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Every field by name (the transition features by their name), JSON-able."""
        values = {name: getattr(self, name) for name in OPTIONS}
        features = values["transition_features"]
        values["transition_features"] = features if isinstance(features, str) else getattr(features, "name", None)
        return values

    def differences(self, other: "ModelConfig") -> dict[str, Any]:
        """The fields whose values differ from ``other``'s, with this config's values."""
        mine, theirs = self.to_dict(), other.to_dict()
        return {name: value for name, value in mine.items() if theirs[name] != value}

    def preset_name(self) -> str | None:
        """The name of the preset this config is exactly, or None."""
        return next((name for name, preset in PRESETS.items() if not self.differences(preset)), None)


OPTIONS: dict[str, Option] = {item.name: item.metadata["option"] for item in dataclasses.fields(ModelConfig)}
"""Every configuration field's :class:`Option`, in declaration order."""

PRESETS: dict[str, ModelConfig] = {
    "contact": ModelConfig(),
    "paper": ModelConfig(
        wrench_observation=False, wrench_min_std=0.0, wrench_dof=None, ordered=False, sticking=False,
        dynamics_order=1, ridge=1e-2,
    ),
}
"""The named presets; ``contact`` is the default."""

DEFAULT_PRESET = "contact"


def resolve_config(preset: str | ModelConfig | None = None, **overrides: Any) -> ModelConfig:
    """The configuration of ``preset`` (a name of :data:`PRESETS` or a :class:`ModelConfig`;
    default ``contact``) with ``overrides`` (see :meth:`ModelConfig.replace`)."""
    if preset is None:
        preset = DEFAULT_PRESET
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    elif not isinstance(preset, ModelConfig):
        raise TypeError(f"preset must be a preset name or a ModelConfig, not {type(preset).__name__}")
    return preset.replace(**overrides) if overrides else preset


def from_header(options: Mapping[str, Any], hyperparameters: Mapping[str, Any], transition_features: Any) -> ModelConfig:
    """The configuration a model file's header describes.

    Files store every field; files written before the configuration existed stored only
    the options that differed from the paper's model (then the default), so a missing
    field takes the ``paper`` preset's value.
    """
    values = {**options, **hyperparameters, "transition_features": transition_features}
    unknown = sorted(set(values) - set(OPTIONS))
    if unknown:
        raise ValueError(f"{unknown[0]!r} is not a model option")
    return dataclasses.replace(PRESETS["paper"], **values)


def preset_values(name: str) -> str:
    """``"contact: 0.2, paper: 0"``: the presets' values of option ``name``, for help texts."""
    return ", ".join(f"{preset}: {_show(getattr(config, name))}" for preset, config in PRESETS.items())


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


__all__ = [
    "DEFAULT_PRESET", "FEATURE_CHOICES", "MAX_DYNAMICS_ORDER", "MAX_MIN_DURATION", "MIRROR_AXES", "ModelConfig",
    "OPTIONS", "Option", "PRESETS", "from_header", "preset_values", "resolve_config",
]
