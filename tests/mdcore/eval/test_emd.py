"""The earth mover's distance: the auction against exact matchings (scipy's assignment)."""

import numpy as np
import pytest
import torch

from mdcore.errors import MdError
from mdcore.eval.emd import EMD_TOLERANCE, auction, emd_approx, emd_exact
from tests.mdcore.eval.helpers import clouds, least_mean_cost


def test_approximate_emd_is_within_its_tolerance_of_the_exact_matching():
    g = torch.Generator().manual_seed(5)
    x = torch.rand(6, 256, 3, generator=g) - 0.5
    y = torch.stack(
        [
            torch.rand(256, 3, generator=g) - 0.5,  # an unrelated cloud
            x[1] + 0.01 * torch.randn(256, 3, generator=g),  # jittered
            x[2] + torch.tensor([0.2, 0.0, -0.1]),  # shifted
            x[3] * torch.tensor([1.3, 0.7, 1.0]),  # stretched
            x[4] + 0.1 * torch.sin(6 * x[4]),  # bent
            x[5][torch.randperm(256, generator=g)],  # the same points, reordered
        ]
    )
    approx, exact = emd_approx(x, y).double(), emd_exact(x, y)
    assert (exact[:5] > 0.005).all()
    assert exact[5] == 0 and approx[5] < 1e-5
    # the cost of a true bijection: never below the least one, and within the bound above it
    assert (approx[:5] >= exact[:5] * (1 - 1e-5)).all()
    assert (approx[:5] <= exact[:5] * (1 + EMD_TOLERANCE) + 1e-6).all()


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_auction_of_tiny_matrices_is_a_near_least_permutation(n):
    g = torch.Generator().manual_seed(n)
    # matrices of very different scales in one batch: each ends at its own increment
    scale = 10.0 ** torch.linspace(-4, 3, 16, dtype=torch.float64)[:, None, None]
    cost = torch.rand(16, n, n, generator=g, dtype=torch.float64) * scale
    match = auction(cost)
    assert match.shape == (16, n) and match.dtype == torch.int64
    for c, m in zip(cost.numpy(), match.numpy(), strict=True):
        assert sorted(m) == list(range(n))
        least = least_mean_cost(c)
        assert least <= c[np.arange(n), m].mean() <= least * (1 + EMD_TOLERANCE) + 1e-12


def test_the_approximate_emd_refuses_points_that_are_not_finite():
    x = clouds(17, 2, 16)
    bad = x.clone()
    bad[1, 3, 0] = torch.nan
    with pytest.raises(MdError, match="EMD needs finite coordinates"):
        emd_approx(x, bad)
