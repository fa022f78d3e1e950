"""k-means initialisation: plain k-means++ (on a subsample of many points) and the ordered (segmental) variant."""

import pytest
import torch

import inference
from inference.kmeans import SUBSAMPLE, nearest_centres


def piecewise(levels, lengths, noise, generator):
    """One sequence ``(T, 1)``: ``levels[i]`` for ``lengths[i]`` steps, plus Gaussian noise."""
    clean = torch.cat([torch.full((n,), float(v), dtype=torch.float64) for v, n in zip(levels, lengths)])
    return (clean + noise * torch.randn(clean.shape, generator=generator, dtype=torch.float64))[:, None]


def test_ordered_kmeans_cuts_every_sequence_into_its_segments():
    generator = torch.Generator().manual_seed(0)
    # Segments 0 and 2 are alike: plain k-means cannot tell them apart, the order can.
    # Noise 0.3 against a level gap of 3 (10 standard deviations): no step is ambiguous.
    first = piecewise([0.0, 3.0, 0.0], [30, 40, 30], 0.3, generator)
    second = piecewise([0.0, 3.0, 0.0], [20, 30, 30], 0.3, generator)
    points = torch.stack([first, torch.cat([second, torch.zeros(20, 1, dtype=torch.float64)])])
    mask = torch.ones(2, 100, dtype=torch.bool)
    mask[1, 80:] = False
    labels = inference.ordered_kmeans(points, mask, 3, generator)
    expected = torch.tensor([0] * 30 + [1] * 40 + [2] * 30)
    assert torch.equal(labels[0], expected)
    assert torch.equal(labels[1, :80], torch.tensor([0] * 20 + [1] * 30 + [2] * 30))
    assert (labels[1, 80:] == -1).all()
    plain = inference.kmeans(points[0], 3, torch.Generator().manual_seed(0)).labels
    assert set(plain[:30].tolist()) & set(plain[70:].tolist())  # k-means mixes segments 0 and 2


@pytest.mark.parametrize("seed", range(5))
def test_ordered_kmeans_labels_never_decrease(seed):
    generator = torch.Generator().manual_seed(seed)
    points = torch.randn(3, 50, 2, generator=generator, dtype=torch.float64)
    mask = torch.arange(50)[None] < torch.tensor([50, 40, 12])[:, None]
    labels = inference.ordered_kmeans(points, mask, 4, generator)
    for row, valid in zip(labels, mask):
        assert (row[valid].diff() >= 0).all()
        assert (row[~valid] == -1).all()


def test_ordered_kmeans_refuses_fewer_steps_than_clusters():
    points = torch.zeros(1, 3, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="at least 4 steps"):
        inference.ordered_kmeans(points, torch.ones(1, 3, dtype=torch.bool), 4, torch.Generator())


def blobs(num_points, centres, spread, generator):
    """``num_points`` points around ``centres (K, D)``, equally many per centre, and their labels."""
    labels = torch.arange(num_points) % centres.shape[0]
    return centres[labels] + spread * torch.randn(num_points, centres.shape[1], generator=generator, dtype=torch.float64), labels


def test_nearest_centres_are_those_of_the_direct_distances():
    generator = torch.Generator().manual_seed(1)
    points = torch.randn(70_000, 5, generator=generator, dtype=torch.float64) + 10.0  # off the origin: the expanded form cancels
    centres = torch.randn(7, 5, generator=generator, dtype=torch.float64) + 10.0
    labels, distances = nearest_centres(points, centres)
    direct = torch.cdist(points, centres, compute_mode="donot_use_mm_for_euclid_dist").square()
    assert torch.equal(labels, direct.argmin(-1))
    torch.testing.assert_close(distances, direct.amin(-1), rtol=1e-9, atol=1e-9)


def test_kmeans_on_many_points_fits_a_subsample_and_labels_every_point():
    generator = torch.Generator().manual_seed(2)
    truth = 4.0 * torch.randn(6, 3, generator=generator, dtype=torch.float64)
    num_points = 4 * SUBSAMPLE
    points, labels = blobs(num_points, truth, 0.3, generator)
    fit = inference.kmeans(points, 6, torch.Generator().manual_seed(0))
    # Every point labelled by its nearest centre, every label used, the inertia of those labels.
    nearest, distances = nearest_centres(points, fit.centres)
    assert torch.equal(fit.labels, nearest)
    assert torch.bincount(fit.labels, minlength=6).min() > 0
    assert fit.inertia == pytest.approx(float((points - fit.centres[fit.labels]).square().sum()), rel=1e-12)
    # Well-separated blobs: the clusters are the blobs, and the centres their means to sampling error.
    match = torch.cdist(fit.centres, truth).argmin(-1)
    assert sorted(match.tolist()) == list(range(6))
    assert torch.equal(match[fit.labels], labels)
    assert (fit.centres - truth[match]).abs().max() < 0.02
    # The same generator seed gives the same result.
    again = inference.kmeans(points, 6, torch.Generator().manual_seed(0))
    assert torch.equal(again.labels, fit.labels) and torch.equal(again.centres, fit.centres)


def test_kmeans_on_few_points_takes_them_all():
    generator = torch.Generator().manual_seed(3)
    points, _ = blobs(500, 4.0 * torch.randn(3, 2, generator=generator, dtype=torch.float64), 0.5, generator)
    fit = inference.kmeans(points, 3, torch.Generator().manual_seed(0))
    # Lloyd's fixed point on all the points: centres are the means of their labels, labels the nearest centres.
    means = torch.stack([points[fit.labels == k].mean(0) for k in range(3)])
    torch.testing.assert_close(fit.centres, means, rtol=1e-12, atol=1e-12)
    assert torch.equal(fit.labels, nearest_centres(points, fit.centres)[0])
