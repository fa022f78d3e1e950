"""k-means initialisation: plain k-means++ and the ordered (segmental) variant."""

import pytest
import torch

import inference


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
