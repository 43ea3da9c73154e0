"""The earth mover's distance between point clouds of equal size, batched over pairs.

EMD(x, y): the mean Euclidean distance between matched points under the bijection x -> y of
least total distance. ``exact`` (:func:`emd_exact`) finds it by the Hungarian method (scipy,
on the CPU); ``approx`` (:func:`emd_approx`) by Bertsekas' auction, batched on the tensors'
device. The auction's result is the cost of a true bijection, so never below the exact EMD,
and it is at most :data:`EMD_TOLERANCE` (a share) above it: an auction that ends at increment
eps is within n * eps of the least total cost, and each pair ends at eps = the tolerance times
a lower bound of its least mean cost (see :func:`auction`).
"""

from __future__ import annotations

import torch

from mdcore.errors import MdError

#: the approximate EMD exceeds the exact one by at most this share (see :func:`auction`)
EMD_TOLERANCE = 0.01

#: the auction's smallest increment, as a share of the largest cost: it ends the auction on
#: identical clouds (where the lower bound is 0) and stays far above float32 rounding
AUCTION_FLOOR = 1e-5

#: the methods, by name: ``approx`` (:func:`emd_approx`) and ``exact`` (:func:`emd_exact`)
EMD_METHODS = ("approx", "exact")


def emd_exact(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """EMD of each pair by the Hungarian method (scipy, on the CPU, float64):
    ``x``, ``y`` [B, P, 3] -> [B]. Cubic in P: about a second a pair at P = 2048."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    costs = []
    for p, q in zip(
        x.detach().cpu().double().numpy(), y.detach().cpu().double().numpy(), strict=True
    ):
        # scipy's cdist, not torch's: one small matrix a pair, where torch's thread pool costs
        # more than the work (4x on a busy 2-core machine)
        cost = cdist(p, q)
        rows, cols = linear_sum_assignment(cost)
        costs.append(cost[rows, cols].mean())
    return torch.tensor(costs, dtype=torch.float64)


def emd_approx(x: torch.Tensor, y: torch.Tensor, tolerance: float = EMD_TOLERANCE) -> torch.Tensor:
    """EMD of each pair by :func:`auction`, batched on the tensors' device: ``x``, ``y``
    [B, P, 3] -> [B], at most ``tolerance`` (a share) above the exact value, never below."""
    cost = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
    match = auction(cost, tolerance)
    return cost.gather(2, match[..., None])[..., 0].mean(1)


def auction(
    cost: torch.Tensor, tolerance: float = EMD_TOLERANCE, factor: float = 5.0
) -> torch.Tensor:
    """A bijection of nearly least total cost for each of B square cost matrices at once.

    :param cost: [B, n, n] finite cost of matching row i to column j.
    :param tolerance: the share by which the mean matched cost may exceed the least one.
    :param factor: how many times smaller the increment becomes from one phase to the next.
    :returns: [B, n] int64, the column matched to each row (a permutation per matrix).

    Bertsekas' auction with epsilon scaling: rows bid for columns at prices, raising the
    price of the column they want most by how much more they want it than their second
    choice, plus an increment eps. An auction that ends at increment eps is within n * eps of
    the least total cost (Bertsekas 1988). Each matrix ends at eps = ``tolerance`` times a
    lower bound of its least mean cost (every row's cheapest entry, or every column's,
    averaged), so its mean matched cost is within ``tolerance`` of the least; or at
    :data:`AUCTION_FLOOR` of its largest cost where that bound is smaller (identical clouds).
    Eps starts at a quarter of the largest cost and shrinks ``factor``-fold per phase, the
    prices carried over: one phase at the final eps from zero prices would take far more
    rounds (price wars of eps-sized steps).
    """
    if not bool(torch.isfinite(cost).all()):
        raise MdError("EMD needs finite coordinates; a cloud has NaN or infinite points")
    count, n, _ = cost.shape
    if n == 1:
        return torch.zeros(count, 1, dtype=torch.int64, device=cost.device)
    lower = torch.maximum(cost.amin(2).mean(1), cost.amin(1).mean(1))
    top = cost.amax((1, 2))
    final = torch.maximum(tolerance * lower, AUCTION_FLOOR * top)
    eps = torch.maximum(top / 4, final)
    price = cost.new_zeros(count, n)
    match = torch.full((count, n), -1, dtype=torch.int64, device=cost.device)  # row -> column
    holder = torch.full((count * n,), -1, dtype=torch.int64, device=cost.device)  # column -> row
    while True:
        settled = (match >= 0).all(1)
        finer = settled & (eps > final)
        if finer.any():
            eps = torch.where(finer, torch.maximum(eps / factor, final), eps)
            # prices matter only relative to each other: keep them small against eps
            price -= price.amin(1, keepdim=True)
            match[finer] = -1
            holder.view(count, n)[finer] = -1
        elif settled.all():
            return match
        _bid_round(cost, price, eps, match, holder)


def _bid_round(
    cost: torch.Tensor,
    price: torch.Tensor,
    eps: torch.Tensor,
    match: torch.Tensor,
    holder: torch.Tensor,
) -> None:
    """One Jacobi round of :func:`auction`, in place: every unmatched row bids for its best
    column; each column goes to its highest bidder, whose bid becomes its price, and the row
    that held it becomes unmatched.

    :param cost: [B, n, n]. :param price: [B, n]. :param eps: [B].
    :param match: [B, n] column of each row, -1 if none. :param holder: [B * n] row of each
        column (flattened), -1 if none.
    """
    count, n, _ = cost.shape
    entry, row = (match < 0).nonzero(as_tuple=True)
    least, column = (cost[entry, row] + price[entry]).topk(2, dim=1, largest=False)
    best = column[:, 0]
    bid = price[entry, best] + (least[:, 1] - least[:, 0]) + eps[entry]
    slot = entry * n + best
    highest = torch.full_like(price.view(-1), -torch.inf).scatter_reduce(0, slot, bid, "amax")
    top = bid == highest[slot]
    # equal highest bids: the highest row index wins, so each column goes to exactly one row
    winner = torch.full_like(holder, -1).scatter_reduce(0, slot[top], row[top], "amax")
    won = top & (winner[slot] == row)
    entry, row, best, slot, bid = entry[won], row[won], best[won], slot[won], bid[won]
    evicted = holder[slot]
    held = evicted >= 0
    match[entry[held], evicted[held]] = -1
    holder[slot] = row
    match[entry, row] = best
    price.view(-1)[slot] = bid
