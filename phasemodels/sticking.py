"""Sticking and resting sub-states in every phase: the tool held still by its contact.

A demonstrated contact phase often begins with the tool sticking: static friction
holds it while the hand's force builds up, until it breaks away and slides (or it
is pushed still into a corner for the whole phase); many phases also end with the
tool at rest (a hold at the goal, a turn against its stop). Sticking looks like
neither the phase's sliding dynamics nor its sliding wrench (no friction force
yet), so without a regime for it each stick of 0.3-0.5 s becomes a phase of its
own and BIC chooses too many phases. With ``sticking`` every phase k has three
sub-states: z = 0 moving (the phase's dynamics), z = 1 sticking and z = 2 resting,
the last two with

    s_{t+1} - s_t | rho_t = k, z_t in {1, 2}  ~  N(0, Sigma_rest),

one rest covariance for all phases. The other emission terms (the wrench
observation) have two classes per phase: one for sticking, one for moving and
resting (the friction of the slide is what the tool feels when it comes to rest).
Within a phase the sub-state runs sticking -> moving -> resting, each step staying
or moving on (the free rows of Q); at the first step and whenever the phase
changes it is drawn from E, moving or sticking. That order makes the phases
identifiable: if a phase could rest after it moved with a wrench of its own, it
could pair any slide with a later push (the slide along a wall with the push into
the next corner), as flexible as two phases. The model is the exact HMM on the 3K
states (k, z), numbered ``3 k + z`` (an :class:`inference.StateSpace` of three sub-states), with

    p(rho_t = j, z_t = b | rho_{t-1} = i, z_{t-1} = a, w_t) = P_ij(w_t) (Q_ab if i == j else E_b).

The sub-state chain costs ``m (m + 1) / 2 + 3`` parameters for the whole model,
the second wrench class ``w + w (w + 1) / 2`` per phase. The queries of
:mod:`inference` report phases (see :mod:`inference.statespace`). With a minimum phase
duration, the steps a phase is forced to stay draw their sub-state from Q alone.

The M-step is exact. Sigma_rest maximises the objective of the sticking and resting
steps with the inverse-Wishart floor of :mod:`inference.regression`, subject to
``Sigma_rest <= B`` (Loewner order), where B is the spread of the increments of the
slowest steps at initialisation (:meth:`StickingSubstate.set_bound`): a still tool
moves no more than the slowest steps, so slow motion (a gentle descent) stays with
the phases' dynamics. The rows of Q and E are the MAP of their expected counts
under a Dirichlet prior with one pseudo-count per free entry (which keeps a
sub-state that the data never use possible).

Initialisation (:class:`phasemodels.InputDrivenARHMM`) clusters the wrench less its
component along the motion (:func:`without_sliding_friction`), so that the stick and
the slide of one contact start in one phase.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from inference import kmeans, linear_gaussian_log_prior

from .components import Parameter, Snapshot, declared_arrays, log_simplex, to_numpy
from .demonstration import FORCE_NAMES, POSITION_NAMES, ROTATION_NAMES, TORQUE_NAMES
from .dynamics import increment_floor

MOVING, STICKING, RESTING = 0, 1, 2  # the sub-states of a phase
SUBSTATES = 3
WRENCH_CLASSES = 2  # per phase: 0 for moving and resting, 1 for sticking
_WRENCH_CLASS = (0, 1, 0)  # of each sub-state
# Log speeds are clustered into rest, slow and fast motion: the slowest cluster is at rest.
SPEED_CLUSTERS = 3
PSEUDO_COUNT = 1.0  # Dirichlet prior of every free row: concentration 1 + PSEUDO_COUNT per free entry


class StickingSubstate(nn.Module):
    """The rest dynamics and the sub-state chain shared by all phases."""

    def __init__(self, state_dim: int, covariance_floor: float, dtype: torch.dtype):
        super().__init__()
        self.state_dim, self.covariance_floor = state_dim, covariance_floor
        half = torch.full((2,), -math.log(2), dtype=dtype)
        self.register_buffer("scale_tril", torch.eye(state_dim, dtype=dtype))
        self.register_buffer("bound_tril", torch.eye(state_dim, dtype=dtype))
        self.register_buffer("log_sticking_next", half.clone())  # log p(moving, sticking | sticking)
        self.register_buffer("log_moving_next", half.clone())  # log p(moving, resting | moving)
        self.register_buffer("log_entry", half.clone())  # log p(moving, sticking) entering a phase
        self.register_buffer("prior_scale", torch.zeros(state_dim, state_dim, dtype=dtype))

    @property
    def covariance(self) -> Tensor:
        """``(m, m)`` Sigma_rest."""
        return self.scale_tril @ self.scale_tril.T

    @property
    def log_stay(self) -> Tensor:
        """``(3, 3)`` log Q over (moving, sticking, resting) while the phase stays."""
        never = torch.tensor(-math.inf, dtype=self.log_entry.dtype, device=self.log_entry.device)
        moving, sticking = self.log_moving_next, self.log_sticking_next
        return torch.stack([
            torch.stack([moving[0], never, moving[1]]),
            torch.stack([sticking[0], sticking[1], never]),
            torch.stack([never, never, torch.zeros_like(never)]),
        ])

    @property
    def log_entry_all(self) -> Tensor:
        """``(3,)`` log E over (moving, sticking, resting): a phase is not entered at rest."""
        return torch.cat([self.log_entry, self.log_entry.new_full((1,), -math.inf)])

    def set_prior(self, data) -> None:
        """The covariance floor of the dynamics (:func:`~phasemodels.dynamics.increment_floor`)."""
        self.prior_scale = increment_floor(data.increment[data.mask], self.covariance_floor)

    def set_bound(self, data, resting: Tensor) -> None:
        """B, the largest Sigma_rest (``bound_tril`` is its Cholesky factor): the second moment of
        the increments of the ``resting (n,)`` valid steps (floored)."""
        increments = data.increment[data.mask][resting]
        moment = (increments.T @ increments + self.prior_scale) / max(increments.shape[0], 1)
        self.bound_tril = torch.linalg.cholesky(0.5 * (moment + moment.T))

    def rest_log_likelihood(self, data) -> Tensor:
        """``(N, T)`` log N(s_{t+1} - s_t; 0, Sigma_rest)."""
        increments = data.increment.reshape(-1, self.state_dim)
        # One solve with every step as a right-hand side (a batch of one solve per step costs far more).
        whitened = torch.linalg.solve_triangular(self.scale_tril, increments.T, upper=False)
        constant = -self.scale_tril.diagonal().log().sum() - 0.5 * self.state_dim * math.log(2 * math.pi)
        return constant - 0.5 * whitened.square().sum(0).reshape(data.increment.shape[:-1])

    def joint_log_likelihood(self, moving: Tensor, data) -> Tensor:
        """``(N, T, 3K)`` state log densities of the dynamics: the phases' ``moving (N, T, K)``,
        the rest's while sticking and resting."""
        rest = self.rest_log_likelihood(data)[..., None].expand_as(moving)
        return torch.stack([moving, rest, rest], -1).flatten(-2)

    @staticmethod
    def state_terms(per_class: Tensor) -> Tensor:
        """``(..., 3K)`` state log densities from a term with ``WRENCH_CLASSES`` classes per phase ``(..., 2K)``."""
        return per_class.unflatten(-1, (-1, WRENCH_CLASSES))[..., list(_WRENCH_CLASS)].flatten(-2)

    @staticmethod
    def class_weights(gamma: Tensor) -> Tensor:
        """``(..., 2K)`` posterior weights of a term's classes from state posteriors ``(..., 3K)``."""
        states = gamma.unflatten(-1, (-1, SUBSTATES))
        classes = torch.tensor(_WRENCH_CLASS, device=gamma.device)
        return states.new_zeros(*states.shape[:-1], WRENCH_CLASSES).index_add_(-1, classes, states).flatten(-2)

    def joint_log_initial(self, log_initial: Tensor) -> Tensor:
        """``(..., 3K)`` log p(rho_1, z_1) from the phases' ``(..., K)``."""
        return (log_initial[..., None] + self.log_entry_all).flatten(-2)

    def joint_log_transition(self, log_transition: Tensor) -> Tensor:
        """``(..., 3K, 3K)`` state transitions from the phases' ``log_transition (..., K, K)``."""
        k = log_transition.shape[-1]
        eye = torch.eye(k, dtype=torch.bool, device=log_transition.device)
        substates = torch.where(eye[:, None, :, None], self.log_stay[None, :, None, :], self.log_entry_all)  # (K, 3, K, 3)
        # Each phase pair's entry copied over its 3 x 3 block, then the blocks' pattern added in
        # place: a copy and an add of the output's size, four times faster than two
        # repeat_interleaves and an add, or one broadcast add over six dimensions.
        shape = (*log_transition.shape[:-2], k, SUBSTATES, k, SUBSTATES)
        joint = log_transition.new_empty(shape)
        joint.copy_(log_transition[..., :, None, :, None].expand(shape))
        joint += substates
        return joint.view(*log_transition.shape[:-2], SUBSTATES * k, SUBSTATES * k)

    def joint_allowed(self, allowed: Tensor) -> Tensor:
        """``(3K, 3K)`` bool: the possible state transitions, from the phases' ``allowed (K, K)``."""
        log_allowed = torch.zeros(allowed.shape, dtype=self.log_entry.dtype, device=allowed.device)
        return self.joint_log_transition(log_allowed.masked_fill(~allowed, -math.inf)).isfinite()

    def m_step(self, data, gamma: Tensor, xi: Tensor, forced: Tensor | None = None) -> None:
        """Exact MAP update from ``gamma (N, T, K, 3)`` and ``xi (N, T - 1, K, 3, K, 3)``, the
        expected counts of the free transitions, and, with a minimum phase duration,
        ``forced (K, 3, 3)``, the sub-state moves of the steps a phase was forced to stay
        (:mod:`inference.statespace`): those draw their sub-state from Q alone."""
        resting = (gamma[..., STICKING] + gamma[..., RESTING]).sum(-1)[data.mask]
        increments = data.increment[data.mask]
        total = resting.sum().clamp_min(torch.finfo(resting.dtype).tiny)
        target = ((resting[:, None] * increments).T @ increments + self.prior_scale) / total
        # The objective -W/2 (log|S| + tr(S^-1 C)) keeps its form in coordinates that whiten
        # B, where S <= B says that every eigenvalue is at most 1: along the eigenvectors of
        # the whitened C it is -log d - c/d each, whose maximum under d <= 1 is min(c, 1).
        whitened = torch.linalg.solve_triangular(self.bound_tril, target, upper=False)
        whitened = torch.linalg.solve_triangular(self.bound_tril, whitened.T, upper=False)
        values, vectors = torch.linalg.eigh(0.5 * (whitened + whitened.T))
        covariance = self.bound_tril @ ((vectors * values.clamp_max(1.0)) @ vectors.T) @ self.bound_tril.T
        self.scale_tril = torch.linalg.cholesky(0.5 * (covariance + covariance.T))
        moves = xi.flatten(0, 1).sum(0)  # (K, 3, K, 3), a contiguous sum (strided ones are slow)
        stays = moves.diagonal(dim1=0, dim2=2).sum(-1)  # (3, 3) sub-state moves within phases
        if forced is not None:
            stays = stays + forced.sum(0)
        pairs = moves.sum(1)  # (K, K, 3): phase i to phase j, entering sub-state b
        entries = gamma[:, 0].sum((0, 1)) + pairs.sum((0, 1)) - torch.einsum("iib->b", pairs)
        self.log_sticking_next = _log_map_probabilities(stays[STICKING, [MOVING, STICKING]])
        self.log_moving_next = _log_map_probabilities(stays[MOVING, [MOVING, RESTING]])
        self.log_entry = _log_map_probabilities(entries[[MOVING, STICKING]])

    def log_prior(self) -> Tensor:
        """The covariance floor and the Dirichlet priors (up to constants)."""
        no_coefficients = self.scale_tril.new_zeros(1, self.state_dim, 0)
        floor = linear_gaussian_log_prior(no_coefficients, self.covariance[None], self.scale_tril.new_zeros(0), self.prior_scale)
        rows = self.log_sticking_next.sum() + self.log_moving_next.sum() + self.log_entry.sum()
        return floor.sum() + PSEUDO_COUNT * rows

    def num_free_parameters(self) -> int:
        """Sigma_rest, the sticking and moving rows of Q, and E."""
        m = self.state_dim
        return m * (m + 1) // 2 + 3

    # -- the component protocol (phasemodels.components) ---------------------------------------

    def parameter_declarations(self) -> tuple[Parameter, ...]:
        """Sigma_rest's Cholesky factor, the free rows of Q and E (log probabilities), the bound B and the floor."""
        m, constraints = self.state_dim, torch.distributions.constraints
        return (
            Parameter("scale_tril", (m, m), constraints.lower_cholesky, "Sigma_rest's Cholesky factor (Sigma_rest <= B)"),
            Parameter("bound_tril", (m, m), constraints.lower_cholesky, "B's Cholesky factor, the largest Sigma_rest", False),
            Parameter("log_sticking_next", (2,), log_simplex, "log p(moving, sticking | sticking)"),
            Parameter("log_moving_next", (2,), log_simplex, "log p(moving, resting | moving)"),
            Parameter("log_entry", (2,), log_simplex, "log p(moving, sticking) entering a phase"),
            Parameter("prior_scale", (m, m), constraints.positive_semidefinite, "inverse-Wishart scale of Sigma_rest", False),
        )

    def snapshot(self) -> Snapshot:
        """The declared buffers, the rest density's ``whitening`` and ``constant``, log Q and log E over all sub-states."""
        eye = torch.eye(self.state_dim, dtype=self.scale_tril.dtype, device=self.scale_tril.device)
        whitening = torch.linalg.solve_triangular(self.scale_tril, eye, upper=False)
        constant = -self.scale_tril.diagonal().log().sum() - 0.5 * self.state_dim * math.log(2 * math.pi)
        return {
            **declared_arrays(self),
            "whitening": to_numpy(whitening),
            "constant": float(constant),
            "log_stay": to_numpy(self.log_stay),
            "log_entry_all": to_numpy(self.log_entry_all),
        }

    def snapshot_for(self, num_phases: int) -> Snapshot:
        """:meth:`snapshot` with the constants of the 3 K states of ``num_phases`` phases: ``substates``
        ``(K, 3, K, 3)``, the sub-state part of every state transition, and ``classes`` ``(3 K,)``, the
        emission class of every state (both through the torch maps)."""
        zeros = torch.zeros(num_phases, num_phases, dtype=self.log_entry.dtype, device=self.log_entry.device)
        substates = self.joint_log_transition(zeros).reshape(num_phases, SUBSTATES, num_phases, SUBSTATES)
        classes = self.state_terms(torch.arange(WRENCH_CLASSES * num_phases, device=self.log_entry.device))
        return {**self.snapshot(), "substates": to_numpy(substates), "classes": to_numpy(classes)}

    def pyro_sites(self) -> None:
        """None: the Pyro model sums over the phases only, so it refuses the sub-state chain."""
        return None

    @staticmethod
    def numpy_joint_log_likelihood(snapshot: dict, moving, step):
        """``(3 K,)`` :meth:`joint_log_likelihood` of one online step (numpy, from :meth:`snapshot_for`):
        the phases' ``moving (K,)``, the rest's density while sticking and resting."""
        whitened = snapshot["whitening"] @ step.increment
        states = moving[:, None].repeat(SUBSTATES, 1)
        states[:, STICKING : RESTING + 1] = snapshot["constant"] - 0.5 * float(whitened @ whitened)
        return states.reshape(-1)

    @staticmethod
    def numpy_state_terms(snapshot: dict, per_class):
        """``(3 K,)`` :meth:`state_terms` of a term's ``(2 K,)`` classes (numpy, from :meth:`snapshot_for`)."""
        return per_class[snapshot["classes"]]

    @staticmethod
    def numpy_joint_log_initial(snapshot: dict, log_initial):
        """``(3 K,)`` :meth:`joint_log_initial` of the phases' ``(K,)`` (numpy)."""
        return (log_initial[:, None] + snapshot["log_entry_all"]).reshape(-1)

    @staticmethod
    def numpy_joint_log_transition(snapshot: dict, log_transition):
        """``(3 K, 3 K)`` :meth:`joint_log_transition` of the phases' ``(K, K)`` (numpy, from :meth:`snapshot_for`)."""
        size = SUBSTATES * log_transition.shape[0]
        return (log_transition[:, None, :, None] + snapshot["substates"]).reshape(size, size)


def _log_map_probabilities(counts: Tensor) -> Tensor:
    """Log of the Dirichlet MAP ``(counts + PSEUDO_COUNT) / sum`` along the last dimension."""
    smoothed = counts + PSEUDO_COUNT
    return smoothed.log() - smoothed.sum(-1, keepdim=True).log()


def slow_steps(increments: Tensor, generator: torch.Generator) -> Tensor:
    """``(n,)`` bool: the slowest of ``SPEED_CLUSTERS`` k-means clusters of log speed (every coordinate standardised)."""
    tiny = torch.finfo(increments.dtype).tiny
    speed = (increments / increments.std(0).clamp_min(tiny)).norm(dim=-1)
    clusters = kmeans(speed.clamp_min(tiny).log()[:, None], SPEED_CLUSTERS, generator)
    return clusters.labels == clusters.centres[:, 0].argmin()


def without_sliding_friction(
    wrench: Tensor, increments: Tensor, state_names: Sequence[str], wrench_names: Sequence[str], generator: torch.Generator
) -> Tensor:
    """``wrench (n, w)`` less its component along the motion ``increments (n, m)`` where the tool moves.

    Sliding friction acts along the motion, so what is left on moving steps is the
    contact's normal load, as on the sticking steps of the same contact: clustering
    it finds contact states rather than stick and slide. Force pairs with the position
    coordinates (x, y, z) and torque with the rotation coordinates (rx, ry, rz), each
    where the layout has them; a pair is moving on the steps that are not its slowest
    (:func:`slow_steps`).
    """
    wrench = wrench.clone()
    for motion_names, load_names in ((POSITION_NAMES, FORCE_NAMES), (ROTATION_NAMES, TORQUE_NAMES)):
        if not (set(motion_names) <= set(state_names) and set(load_names) <= set(wrench_names)):
            continue
        motion = increments[:, [state_names.index(name) for name in motion_names]]
        columns = [wrench_names.index(name) for name in load_names]
        load = wrench[:, columns]
        direction = motion / motion.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(motion.dtype).tiny)
        along = (load * direction).sum(-1, keepdim=True) * direction
        moving = ~slow_steps(motion, generator)
        wrench[:, columns] = torch.where(moving[:, None], load - along, load)
    return wrench


def initial_substates(phases: Tensor, slow: Tensor) -> Tensor:
    """``(N, T)`` sub-state labels for hard phase labels ``phases (N, T)`` and ``slow (N, T)`` steps:
    a slow step sticks until a step of its run of the phase has moved, then it rests."""
    steps = torch.arange(phases.shape[1], device=phases.device).expand_as(phases)
    starts = torch.ones_like(slow)
    starts[:, 1:] = phases[:, 1:] != phases[:, :-1]
    run_start = torch.where(starts, steps, torch.zeros_like(steps)).cummax(1).values
    moving = (~slow).long()
    moved = moving.cumsum(1)
    before_run = moved.gather(1, run_start) - moving.gather(1, run_start)
    return torch.where(slow, torch.where(moved > before_run, RESTING, STICKING), MOVING)
