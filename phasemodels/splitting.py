"""Warm starts for model selection: a model of K phases from a fitted one of K - 1, by splitting a phase.

:func:`split_phase` copies phase ``j`` of a fitted :class:`~phasemodels.InputDrivenARHMM`
into two consecutive phases ``j`` ("a") and ``j + 1`` ("b") with the same emission terms,
and sets the transitions so that the pair, taken together, is the old phase:

* every transition into the old phase is shared, ``r`` into a and ``1 - r`` into b (the
  initial probabilities too);
* a leaves with the old phase's probabilities and stays in the pair with the old stay
  probability, of which the fraction ``rho`` stays in a and ``1 - rho`` moves to b;
* b leaves with the old phase's probabilities and stays in the pair with the old stay
  probability, of which the fraction ``eps`` moves back to a (none when the phases are
  ordered: b -> a is a structural zero there).

Each of these is a constant added to the weight of the transition features' constant
(the last feature, exactly 1), so it holds at every input. Since a and b then leave
to every other phase with the same probabilities, the chain is lumpable: summed over
the pair, the split model is the old model exactly, and the data's likelihood is
unchanged (up to round-off). Exactly so for models without sticking sub-states and
with ``min_duration`` 1; with sticking sub-states the sub-state is drawn afresh on the
move from a to b (a phase change), so the split likelihood is slightly lower (about
one sub-state entry per visit of the phase), and a minimum duration applies to a and b
separately.

The pair is not a saddle of EM, as two identical copies with identical rows would be: b
cannot (or hardly) go back to a, so within every visit the posterior puts a first and b
after it, and the first M-step fits a to the visits' beginnings and b to their ends.
``rho`` is set so that a lasts about half of a typical visit (its posterior length) and
``r`` so that most visits begin in a.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .dynamics import LinearGaussianDynamics
from .sticking import WRENCH_CLASSES
from .wrench_observation import WrenchObservation

if TYPE_CHECKING:
    from .model import InputDrivenARHMM, PreparedData

ENTRY_SHARE = 0.9  # r: of the transitions into the split phase, the share that enters a
RETURN_SHARE = 1e-3  # eps: of b's stay in the pair, the share back to a (models that are not ordered)
# rho is 1 - 2 / (typical visit length), clipped to this range: a visit of L steps then
# stays in a for about L / 2 steps a priori (at least one step, and b gets a chance).
MIN_STAY_SHARE, MAX_STAY_SHARE = 0.5, 1.0 - 1e-6


def phase_statistics(model: "InputDrivenARHMM", data: "PreparedData") -> tuple[Tensor, Tensor]:
    """``(K,)`` expected steps of every phase and ``(K,)`` expected visits (entries) of it, under ``model``."""
    posterior = model.state_space.posterior(model.potentials(data))
    mass = posterior.gamma.sum((0, 1))
    pairs = posterior.xi.sum((0, 1))
    entries = posterior.gamma[:, 0].sum(0) + pairs.sum(0) - pairs.diagonal()
    return mass, entries


def widest_phase(mass: Tensor) -> int:
    """The phase with the most posterior mass: the one most likely to lump two phases."""
    return int(mass.argmax())


def split_phase(model: "InputDrivenARHMM", phase: int, typical_length: float = 100.0) -> "InputDrivenARHMM":
    """A new model of ``model.n_phases + 1`` phases: ``model`` with ``phase`` split into two (module docstring).

    Args:
        model: a built (fitted) model; it is not changed.
        phase: the phase to split (0-based); it becomes phases ``phase`` and ``phase + 1``.
        typical_length: steps of a typical visit of that phase (sets ``rho``).
    """
    from .model import InputDrivenARHMM

    model._require_built()
    k = model.n_phases
    if not 0 <= phase < k:
        raise ValueError(f"phase must be one of 0 .. {k - 1}, got {phase!r}")
    larger = InputDrivenARHMM(k + 1, preset=model.config, dtype=model.dtype)
    larger.build(model.state_names, model.wrench_names, model.transitions.feature_dim)
    copy_split_parameters(larger, model, phase, typical_length)
    return larger


def initialize_from_split(
    model: "InputDrivenARHMM", smaller: "InputDrivenARHMM", data: "PreparedData", phase: int | None = None
) -> int:
    """Set ``model`` (K phases, built on ``data``) to ``smaller`` (K - 1, fitted) with one phase split.

    The phase is ``phase``, or else the one with the most posterior mass under ``smaller``
    on ``data``; the typical visit length is its posterior mass over its expected number
    of visits. Returns the split phase.
    """
    if smaller.n_phases + 1 != model.n_phases:
        raise ValueError(f"a model of {model.n_phases} phases starts from one of {model.n_phases - 1}, not {smaller.n_phases}")
    if smaller.config != model.config or (smaller.state_names, smaller.wrench_names) != (model.state_names, model.wrench_names):
        raise ValueError("the smaller model must have the same configuration and column layout")
    mass, entries = phase_statistics(smaller, data)
    chosen = widest_phase(mass) if phase is None else int(phase)
    length = float(mass[chosen] / entries[chosen].clamp_min(1e-12))
    copy_split_parameters(model, smaller, chosen, length)
    return chosen


@torch.no_grad()
def copy_split_parameters(model: "InputDrivenARHMM", smaller: "InputDrivenARHMM", phase: int, typical_length: float) -> None:
    """Write ``smaller`` with ``phase`` split into the built ``model`` of one more phase (in place)."""
    k = smaller.n_phases
    if model.n_phases != k + 1:
        raise ValueError(f"model has {model.n_phases} phases, not {k + 1}")
    # The old phase of each new phase: a and b are both the split phase.
    source = torch.tensor([p if p <= phase else p - 1 for p in range(k + 1)], device=smaller.goal.device)
    class_source = (WRENCH_CLASSES * source[:, None] + torch.arange(WRENCH_CLASSES, device=source.device)).flatten()
    state = model.state_dict()
    old = smaller.state_dict()
    phase_modules = {f"emissions.{i}." for i, c in enumerate(model.emissions) if isinstance(c, LinearGaussianDynamics)}
    class_modules = {f"emissions.{i}." for i, c in enumerate(model.emissions) if isinstance(c, WrenchObservation)}
    for name, value in state.items():
        if name.startswith("transitions."):
            continue
        before = old[name]
        if before.shape == value.shape:
            state[name] = before.clone()
            continue
        module = name[: name.rindex(".") + 1]
        if module in phase_modules and before.shape[0] == k:
            state[name] = before[source].clone()
        elif module in class_modules and model.sticking and before.shape[0] == WRENCH_CLASSES * k:
            state[name] = before[class_source].clone()
        elif module in class_modules and before.shape[0] == k:
            state[name] = before[source].clone()
        else:
            raise ValueError(f"do not know how to split {name} of shape {tuple(before.shape)}")
    initial, transition = split_transition_weights(
        smaller.transitions.initial_weights, smaller.transitions.transition_weights, phase, typical_length, model.ordered
    )
    state["transitions.initial_weights"] = initial
    state["transitions.transition_weights"] = transition
    state["transitions.prior_precision"] = old["transitions.prior_precision"].clone()
    model.load_state_dict(state)
    for component in model.emissions:  # fitted already: no start from labels
        if isinstance(component, WrenchObservation):
            component.starting = False


def split_transition_weights(
    initial: Tensor, transition: Tensor, phase: int, typical_length: float, ordered: bool
) -> tuple[Tensor, Tensor]:
    """Initial ``(K + 1, D)`` and transition ``(K + 1, K + 1, D)`` weights with ``phase`` split (module docstring).

    ``initial (K, D)`` has the reference class 0 (zero weights) and ``transition (K, K, D)``
    the reference stay ``W[i, i] = 0``; so do the results. The last feature is the constant.
    """
    k, d = initial.shape
    j, a, b = phase, phase, phase + 1
    source = [p if p <= j else p - 1 for p in range(k + 1)]
    constant = torch.zeros(d, dtype=initial.dtype, device=initial.device)
    constant[-1] = 1.0
    entry_a, entry_b = math.log(ENTRY_SHARE), math.log1p(-ENTRY_SHARE)
    stay = min(max(1.0 - 2.0 / max(typical_length, 1.0), MIN_STAY_SHARE), MAX_STAY_SHARE)
    to_b = math.log1p(-stay) - math.log(stay)  # a -> b against a -> a (the reference)
    back = None if ordered else math.log(RETURN_SHARE) - math.log1p(-RETURN_SHARE)  # b -> a against b -> b

    logits = initial[source].clone()
    logits[a] += entry_a * constant
    logits[b] += entry_b * constant
    new_initial = logits - logits[0]

    new = transition[source][:, source].clone()  # (K + 1, K + 1, D): row and column of the old phases
    for row in range(k + 1):
        if row in (a, b):
            continue
        new[row, a] += entry_a * constant
        new[row, b] += entry_b * constant
    # Row a: stays 0 (reference), moves to b with log odds to_b, and leaves as the old phase did,
    # shifted by log(1 + e^to_b) so that a -> (a or b) keeps the old stay probability.
    new[a, a] = 0.0
    new[a, b] = to_b * constant
    leave_a = math.log1p(math.exp(to_b))
    new[b, b] = 0.0
    new[b, a] = (0.0 if back is None else back) * constant
    leave_b = 0.0 if back is None else math.log1p(math.exp(back))
    for column in range(k + 1):
        if column in (a, b):
            continue
        new[a, column] += leave_a * constant
        new[b, column] += leave_b * constant
    if ordered:  # structural zeros carry no weight (the prior counts every weight)
        new[~torch.ones(k + 1, k + 1, dtype=torch.bool, device=new.device).triu()] = 0.0
    return new_initial, new
