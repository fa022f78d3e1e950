"""k-means with k-means++ seeding, used to initialise EM from per-step features."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class KMeansResult(NamedTuple):
    """Cluster centres ``(K, D)``, labels ``(n,)`` and the within-cluster sum of squares."""

    centres: Tensor
    labels: Tensor
    inertia: float


def kmeans(points: Tensor, num_clusters: int, generator: torch.Generator, max_iter: int = 100) -> KMeansResult:
    """Lloyd's algorithm from a k-means++ start on ``points (n, D)``.

    The caller standardises the features; a cluster that empties is re-seeded at
    the point farthest from its centre, so every label is used when ``n >= K``.
    """
    num_points = points.shape[0]
    if num_points < num_clusters:
        raise ValueError(f"k-means needs at least {num_clusters} points, got {num_points}")
    centres = _plus_plus(points, num_clusters, generator)
    labels = torch.full((num_points,), -1, dtype=torch.long, device=points.device)
    for _ in range(max_iter):
        distances = torch.cdist(points, centres).square()
        new_labels = distances.argmin(-1)
        counts = torch.bincount(new_labels, minlength=num_clusters)
        if (counts == 0).any():
            farthest = distances.gather(1, new_labels[:, None]).squeeze(1).argmax()
            new_labels[farthest] = int((counts == 0).nonzero()[0])
            counts = torch.bincount(new_labels, minlength=num_clusters)
        sums = torch.zeros_like(centres).index_add_(0, new_labels, points)
        centres = sums / counts[:, None].to(points.dtype)
        if torch.equal(new_labels, labels):
            break
        labels = new_labels
    inertia = float(torch.cdist(points, centres).square().gather(1, labels[:, None]).sum())
    return KMeansResult(centres, labels, inertia)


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
