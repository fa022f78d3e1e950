"""A known input-driven AR-HMM and wrench profiles to sample test data from.

Phase k moves the tool at its own velocity ``v_k`` with a small compliance to the
force; the vertical force steps through levels (free, light contact, firm
contact, ...) at random times, and the transitions switch phase when the force
crosses the midpoint between levels. Used by tests, benchmarks and the README's
first example; parameters are in SI units (m, s, N).
"""

from __future__ import annotations

import numpy as np
import torch

from .demonstration import Demonstration
from .model import InputDrivenARHMM

FORCE_STEP = 5.0  # N between the force levels of consecutive phases
SAMPLE_PERIOD = 0.01  # s
NOISE_STD = 1e-4  # m per step: 0.1 mm, a good motion-capture or robot encoder


def reference_model(n_phases: int = 3, noise_std: float = NOISE_STD, sharpness: float = 3.0) -> InputDrivenARHMM:
    """A force-driven model whose phases have distinct velocities (m/s) and force levels.

    Transitions into phase j fire when ``f_z`` is near level ``j * FORCE_STEP``:
    the logit of ``i -> j`` is ``-sharpness * |f_z - j FORCE_STEP|`` made linear
    as a quadratic-free hinge of ``f_z`` about the midpoints, offset so that
    staying is preferred unless the force clearly says otherwise.
    """
    model = InputDrivenARHMM(n_phases, "force", preset="paper").build(("x", "y", "z"), ("fx", "fy", "fz"))
    k = n_phases
    angles = np.linspace(0, 2 * np.pi, k, endpoint=False)
    velocity = np.stack([0.04 * np.cos(angles), 0.04 * np.sin(angles), -0.02 * np.ones(k)], -1)
    dyn = model.dynamics
    dyn.input_matrix = torch.zeros(k, 3, 4, dtype=torch.float64)
    dyn.input_matrix[:, :, -1] = torch.as_tensor(velocity * SAMPLE_PERIOD)
    dyn.input_matrix[:, 2, 2] = 2e-6  # compliance: 2 micrometres per step and newton
    dyn.scale_tril = noise_std * torch.eye(3, dtype=torch.float64).expand(k, 3, 3).clone()
    levels = FORCE_STEP * np.arange(k)
    # Logit of moving i -> j, relative to staying (reference 0): sharpness * (f_z - midpoint) * sign,
    # minus a switching cost; from phase i only the neighbouring levels are reachable quickly.
    weights = torch.zeros(k, k, 4, dtype=torch.float64)
    for i in range(k):
        for j in range(k):
            if i == j:
                continue
            midpoint = 0.5 * (levels[i] + levels[j])
            direction = 1.0 if j > i else -1.0
            weights[i, j, 2] = direction * sharpness
            weights[i, j, 3] = -direction * sharpness * midpoint - 4.0 - 6.0 * (abs(i - j) - 1)
    model.transitions.transition_weights = weights
    initial = torch.zeros(k, 4, dtype=torch.float64)
    initial[1:, 3] = -8.0
    model.transitions.initial_weights = initial
    return model


def force_profile(num_samples: int, n_phases: int, rng: np.random.Generator, noise: float = 1.0) -> np.ndarray:
    """``(num_samples, 3)`` wrench whose ``f_z`` visits the levels 0, 5, 10, ... in order.

    Each level lasts a random share of the demonstration (at least 10 %), with
    smoothed Gaussian noise of ``noise`` newtons on every axis.
    """
    shares = rng.dirichlet(np.full(n_phases, 4.0)) * 0.7 + 0.3 / n_phases
    bounds = np.concatenate([[0], np.cumsum(shares)]) * num_samples
    level = np.searchsorted(bounds[1:-1], np.arange(num_samples), side="right")
    kernel = np.ones(5) / 5
    jitter = np.stack([np.convolve(rng.normal(0, noise * np.sqrt(5), num_samples), kernel, "same") for _ in range(3)], -1)
    wrench = jitter
    wrench[:, 2] += FORCE_STEP * level
    return wrench


def sample_demonstrations(
    model: InputDrivenARHMM, num_demos: int, num_samples: int, seed: int
) -> list[Demonstration]:
    """Sample ``num_demos`` demonstrations of ``num_samples`` samples from ``model``."""
    rng = np.random.default_rng(seed)
    wrenches = [force_profile(num_samples, model.n_phases, rng) for _ in range(num_demos)]
    start = rng.normal(0, 0.05, size=(num_demos, 3))
    return model.sample(wrenches, start, generator=torch.Generator().manual_seed(seed))
