"""k-means for initialising EM from per-step features: k-means++ seeding, and an ordered
(segmental) variant whose clusters follow each other in time, for left-to-right models.

Plain k-means on more than :data:`SUBSAMPLE` points runs on that many of them, drawn by
the caller's generator, and then labels every point by its nearest centre: the centres
of 32,768 points err by well under a per cent of the clusters' spread at the handful of
clusters EM starts from, and a start is all they are for, while Lloyd's iterations over
10^6 points took most of an initialisation (about 0.1 s each, up to 100 of them).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .messages import most_likely_path
from .potentials import HMMPotentials


# Plain k-means on more points than this fits its centres on this many of them.
SUBSAMPLE = 1 << 15
# The nearest centres of all points are found this many points at a time (memory bound).
_CHUNK = 1 << 16


class KMeansResult(NamedTuple):
    """Cluster centres ``(K, D)``, labels ``(n,)`` and the within-cluster sum of squares."""

    centres: Tensor
    labels: Tensor
    inertia: float


def kmeans(points: Tensor, num_clusters: int, generator: torch.Generator, max_iter: int = 100) -> KMeansResult:
    """Lloyd's algorithm from a k-means++ start on ``points (n, D)``.

    The caller standardises the features; a cluster that empties is re-seeded at
    the point farthest from its centre, so every label is used when ``n >= K``.
    Beyond :data:`SUBSAMPLE` points the centres are those of Lloyd's algorithm on
    :data:`SUBSAMPLE` points drawn without replacement by ``generator``, every point's
    label is its nearest centre and the inertia is that of these labels; every label is
    still used (each cluster keeps at least the subsample's points it ended with, up to
    ties). Distances are taken as |x|^2 - 2 x . c + |c|^2 (:func:`nearest_centres`).
    """
    num_points = points.shape[0]
    if num_points < num_clusters:
        raise ValueError(f"k-means needs at least {num_clusters} points, got {num_points}")
    if num_points <= SUBSAMPLE:
        return _lloyd(points, num_clusters, generator, max_iter)
    chosen = torch.randperm(num_points, generator=generator, device=generator.device)[:SUBSAMPLE].to(points.device)
    centres = _lloyd(points[chosen], num_clusters, generator, max_iter).centres
    labels, _ = nearest_centres(points, centres)
    return KMeansResult(centres, labels, _inertia(points, centres, labels))


def nearest_centres(points: Tensor, centres: Tensor) -> tuple[Tensor, Tensor]:
    """The label ``(n,)`` of the nearest of ``centres (K, D)`` to each of ``points (n, D)`` and its
    squared distance ``(n,)``, as |x|^2 - 2 x . c + |c|^2 by one product per chunk of points
    (distances clamped at zero, where round-off takes them below)."""
    labels = torch.empty(points.shape[0], dtype=torch.long, device=points.device)
    distances = torch.empty(points.shape[0], dtype=points.dtype, device=points.device)
    centre_norms = centres.square().sum(-1)[:, None]
    for start in range(0, points.shape[0], _CHUNK):
        block = points[start : start + _CHUNK]
        # (K, chunk), so that the product and the minimum run along the points (several times
        # the speed of the (chunk, K) layout for a handful of centres).
        squares = torch.addmm(centre_norms, centres, block.T, alpha=-2.0)  # |c|^2 - 2 x . c
        nearest = squares.min(0)
        labels[start : start + _CHUNK] = nearest.indices
        distances[start : start + _CHUNK] = (nearest.values + block.square().sum(-1)).clamp_min(0.0)
    return labels, distances


def _lloyd(points: Tensor, num_clusters: int, generator: torch.Generator, max_iter: int) -> KMeansResult:
    """Lloyd's algorithm from a k-means++ start on all of ``points`` (see :func:`kmeans`)."""
    num_points = points.shape[0]
    centres = _plus_plus(points, num_clusters, generator)
    labels = torch.full((num_points,), -1, dtype=torch.long, device=points.device)
    for _ in range(max_iter):
        new_labels, distances = nearest_centres(points, centres)
        counts = torch.bincount(new_labels, minlength=num_clusters)
        if (counts == 0).any():
            farthest = distances.argmax()
            new_labels[farthest] = int((counts == 0).nonzero()[0])
            counts = torch.bincount(new_labels, minlength=num_clusters)
        sums = torch.zeros_like(centres).index_add_(0, new_labels, points)
        centres = sums / counts[:, None].to(points.dtype)
        if torch.equal(new_labels, labels):
            break
        labels = new_labels
    return KMeansResult(centres, labels, _inertia(points, centres, labels))


def _inertia(points: Tensor, centres: Tensor, labels: Tensor) -> float:
    """Sum of the squared distances of ``points`` to their clusters' centres (chunks of points)."""
    return float(sum((points[i : i + _CHUNK] - centres[labels[i : i + _CHUNK]]).square().sum() for i in range(0, points.shape[0], _CHUNK)))


def ordered_kmeans(
    points: Tensor, mask: Tensor, num_clusters: int, generator: torch.Generator, max_iter: int = 50
) -> Tensor:
    """Segmental k-means: ``(N, T)`` labels that never decrease in time along any sequence.

    Each of the ``N`` sequences of ``points (N, T, D)`` (valid steps ``mask (N, T)``, a
    prefix) is cut into contiguous segments, cluster 0 first; a cluster may be
    skipped. The algorithm alternates the best such labelling of every sequence for
    the current centres (a left-to-right Viterbi pass on squared distances) with the
    centres as the means of their points, until the labels stop changing. It starts
    from cuts halfway between equal shares of every sequence and cuts drawn at random
    by ``generator``, so restarts differ. Plain k-means ignores time and lumps
    look-alike steps from different parts of a task (resting at the start of a
    segment and a static push at its end); the order keeps them apart.

    A sequence shorter than ``num_clusters`` skips clusters; one that no step starts in
    is centred at the origin. Padded steps get label -1. The caller standardises the features.
    """
    num_sequences, num_steps, _ = points.shape
    lengths = mask.sum(-1)
    if int(lengths.sum()) < num_clusters:
        raise ValueError(f"ordered k-means needs at least {num_clusters} steps, got {int(lengths.sum())}")
    progress = torch.arange(num_steps, device=points.device, dtype=points.dtype)[None] / lengths[:, None]
    drawn = torch.rand(num_sequences, num_clusters - 1, generator=generator, dtype=points.dtype, device=generator.device)
    even = torch.arange(1, num_clusters, dtype=points.dtype) / num_clusters
    cuts = (0.5 * even + 0.5 * drawn.sort(-1).values).to(points.device)
    labels = (progress[:, :, None] >= cuts[:, None, :]).sum(-1)
    allowed = torch.ones(num_clusters, num_clusters, dtype=torch.bool, device=points.device).triu()
    log_transition = torch.zeros((), dtype=points.dtype, device=points.device).masked_fill(~allowed, -torch.inf)
    log_transition = log_transition.expand(num_sequences, max(num_steps - 1, 0), num_clusters, num_clusters)
    log_initial = points.new_zeros(num_sequences, num_clusters)
    centres = points.new_zeros(num_clusters, points.shape[-1])
    for _ in range(max_iter):
        members = torch.nn.functional.one_hot(labels.clamp_min(0), num_clusters).to(points.dtype) * mask[..., None]
        counts = members.sum((0, 1))
        sums = torch.einsum("ntk,ntd->kd", members, points)
        centres = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centres)
        scores = -0.5 * (points[:, :, None, :] - centres).square().sum(-1)
        paths, _ = most_likely_path(HMMPotentials(log_initial, log_transition, scores, mask))
        converged = torch.equal(paths, torch.where(mask, labels, -1))
        labels = paths
        if converged:
            break
    return torch.where(mask, labels, -1)


def _plus_plus(points: Tensor, num_clusters: int, generator: torch.Generator) -> Tensor:
    """k-means++ seeding (Arthur and Vassilvitskii, 2007)."""
    cpu_generator_device = generator.device
    first = torch.randint(points.shape[0], (1,), generator=generator, device=cpu_generator_device)
    centres = [points[first.to(points.device)].squeeze(0)]
    nearest = (points - centres[0]).square().sum(-1)
    for _ in range(1, num_clusters):
        total = nearest.sum()
        if total <= 0:
            probabilities = torch.full_like(nearest, 1.0 / nearest.numel())
        else:
            probabilities = nearest / total
        index = torch.multinomial(probabilities.to(cpu_generator_device), 1, generator=generator).to(points.device)
        centres.append(points[index].squeeze(0))
        nearest = torch.minimum(nearest, (points - centres[-1]).square().sum(-1))
    return torch.stack(centres)
