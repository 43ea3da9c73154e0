"""Shared by the evaluation tests: random clouds and the exact matching they are checked
against."""

import numpy as np
import torch


def clouds(seed: int, n: int, points: int, dtype=torch.float64) -> torch.Tensor:
    """[n, points, 3] random clouds, each its own anisotropic Gaussian: one distribution."""
    g = torch.Generator().manual_seed(seed)
    axes = 0.05 + 0.15 * torch.rand(n, 1, 3, generator=g, dtype=dtype)
    return axes * torch.randn(n, points, 3, generator=g, dtype=dtype)


def least_mean_cost(cost: np.ndarray) -> float:
    """The mean cost of the least bijection of a square cost matrix (scipy's assignment)."""
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(cost)
    return cost[rows, cols].mean()


def emd_reference(x: np.ndarray, y: np.ndarray) -> float:
    return least_mean_cost(np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)))
