"""Generative metrics between two sets of shapes: MMD, COV and 1-NNA under CD and EMD, and JSD.

The definitions are PointFlow's (Yang et al. 2019, ``compute_all_metrics`` and
``jsd_between_point_cloud_sets``), the ones MeshDiffusion's and most shape-generation tables
report:

* a shape is a cloud of P points, normalised first (bounding-box centre at the origin,
  longest side 1): :mod:`mdcore.eval.shapes` loads them;
* CD(x, y): the mean squared distance from each point of x to its nearest point of y, plus the
  same from y to x (a sum of the two means);
* EMD(x, y): the earth mover's distance of :mod:`mdcore.eval.emd` (``exact`` or ``approx``);
* with ``m_rs[r, s]`` the distance from reference r to generated shape s, and ``m_rr``,
  ``m_ss`` within each set: MMD is the mean over references of the distance to the nearest
  generated shape; COV the share of references that are the nearest reference of at least one
  generated shape; 1-NNA the leave-one-out accuracy of the 1-nearest-neighbour classifier on
  the union of both sets (about 50% when the sets come from one distribution, 0% when one set
  copies the other, 100% when they are apart);
* JSD: the Jensen-Shannon divergence (natural log, at most ln 2) between the two sets'
  distributions of points over a 28^3 grid of points spanning [-0.5, 0.5]^3 (PointFlow's grid,
  spacing 1/27; each point counts at its nearest grid point). PointFlow clips its grid to the
  unit ball; shapes normalised to longest side 1 reach the cube's corners, so md keeps the
  whole cube, and a point outside it counts at the nearest border point.

Ties. COV: a generated shape as near to several references covers the first of them (lowest
index, as ``argmin``). 1-NNA: a shape whose nearest distance is shared by several others
scores the share of those in its own set, the expected accuracy of breaking the tie at
random (PointFlow leaves it to ``topk``). Ties only arise between identical clouds.

:func:`evaluate` reports the numbers in the scales of published tables (:data:`SCALES`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch

from mdcore.errors import MdError
from mdcore.eval.emd import EMD_METHODS, emd_approx, emd_exact

#: grid points per axis of the JSD's occupancy grid, spanning [-0.5, 0.5]
JSD_RESOLUTION = 28

#: most distances one batch of pairs holds at once (CD: P * P per pair; bounds memory)
BLOCK = 2**25

#: metric -> (factor, unit) of the reported numbers, as published tables give them
SCALES: dict[str, tuple[float, str]] = {
    "mmd_cd": (1e3, "x10^3"),
    "mmd_emd": (1e2, "x10^2"),
    "cov_cd": (1e2, "%"),
    "cov_emd": (1e2, "%"),
    "nna_cd": (1e2, "%"),
    "nna_emd": (1e2, "%"),
    "jsd": (1e3, "x10^3"),
}

#: the distance of each pair of a batch: ``(x [B, P, 3], y [B, Q, 3]) -> [B]``
Distance = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class GenerativeMetrics:
    """The seven metrics in their reported scales (:data:`SCALES`)."""

    mmd_cd: float
    mmd_emd: float
    cov_cd: float
    cov_emd: float
    nna_cd: float
    nna_emd: float
    jsd: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def chamfer_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """CD of each pair: ``x`` [B, P, 3] and ``y`` [B, Q, 3] -> [B] (squared distances)."""
    # the direct path: the matmul one loses the small distances to cancellation
    d = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist").square()
    return d.amin(2).mean(1) + d.amin(1).mean(1)


def _pairwise(
    a: torch.Tensor,
    b: torch.Tensor | None,
    distance: Distance,
    per_batch: int,
    on_pairs: Callable[[int], None] | None,
) -> torch.Tensor:
    """[N_a, N_b] float64 (CPU) of ``distance`` between the shapes of ``a`` and ``b``,
    ``per_batch`` pairs at a time; ``b`` None: ``a`` with itself, each unordered pair computed
    once (both distances are symmetric), 0 on the diagonal."""
    other = a if b is None else b
    if b is None:
        rows, cols = torch.triu_indices(len(a), len(a), offset=1)
    else:
        grid = torch.meshgrid(torch.arange(len(a)), torch.arange(len(b)), indexing="ij")
        rows, cols = (g.flatten() for g in grid)
    out = torch.zeros(len(a), len(other), dtype=torch.float64)
    for start in range(0, len(rows), per_batch):
        r, c = rows[start : start + per_batch], cols[start : start + per_batch]
        x, y = a.index_select(0, r.to(a.device)), other.index_select(0, c.to(a.device))
        out[r, c] = distance(x, y).detach().double().cpu()
        if on_pairs is not None:
            on_pairs(len(r))
    return out + out.T if b is None else out


def pairwise_chamfer(
    a: torch.Tensor,
    b: torch.Tensor | None = None,
    *,
    device: str | torch.device = "cpu",
    block: int = BLOCK,
    on_pairs: Callable[[int], None] | None = None,
) -> torch.Tensor:
    """CD between every shape of ``a`` [N_a, P, 3] and every shape of ``b`` [N_b, Q, 3]
    (``b`` None: ``a`` with itself): [N_a, N_b] float64 on the CPU.

    :param device: where the distances are computed, ``block`` of them at a time at most.
    :param on_pairs: called with the number of pairs each batch computed.
    """
    a = a.to(device)
    b = None if b is None else b.to(device)
    per_batch = max(1, block // (a.shape[1] * (a if b is None else b).shape[1]))
    return _pairwise(a, b, chamfer_distances, per_batch, on_pairs)


def pairwise_emd(
    a: torch.Tensor,
    b: torch.Tensor | None = None,
    *,
    method: str = "approx",
    device: str | torch.device = "cpu",
    block: int = BLOCK,
    on_pairs: Callable[[int], None] | None = None,
) -> torch.Tensor:
    """EMD between every shape of ``a`` [N_a, P, 3] and every shape of ``b`` [N_b, P, 3]
    (``b`` None: ``a`` with itself): [N_a, N_b] float64 on the CPU.

    :param method: ``approx`` (:func:`emd_approx` on ``device``, ``block`` costs at a time
        at most) or ``exact`` (:func:`emd_exact`, on the CPU whatever ``device``).
    :param on_pairs: called with the number of pairs each batch computed.
    :raises MdError: an unknown method, or shapes of unequal point counts.
    """
    if method not in EMD_METHODS:
        raise MdError(f"unknown EMD method {method!r}; use {' or '.join(EMD_METHODS)}")
    points = a.shape[1]
    if b is not None and b.shape[1] != points:
        raise MdError(
            f"EMD matches points one to one: both sets need the same number of points per "
            f"shape, got {points} and {b.shape[1]}"
        )
    if method == "exact":
        return _pairwise(a, b, emd_exact, 1, on_pairs)
    a = a.to(device)
    b = None if b is None else b.to(device)
    return _pairwise(a, b, emd_approx, max(1, block // points**2), on_pairs)


def mmd_cov(m_rs: torch.Tensor) -> tuple[float, float]:
    """``(MMD, COV)`` from the distances ``m_rs`` [N_r, N_s] of references to generated
    shapes: the mean distance of each reference to its nearest generated shape, and the
    share (0..1) of references nearest to at least one generated shape (ties: the first)."""
    mmd = float(m_rs.amin(1).mean())
    covered = m_rs.argmin(0).unique().numel()
    return mmd, covered / m_rs.shape[0]


def one_nna(m_rr: torch.Tensor, m_rs: torch.Tensor, m_ss: torch.Tensor) -> float:
    """Leave-one-out 1-NN accuracy (0..1) on the union of references and generated shapes.

    :param m_rr: [N_r, N_r] distances among references.
    :param m_rs: [N_r, N_s] distances of references to generated shapes.
    :param m_ss: [N_s, N_s] distances among generated shapes.

    A shape whose nearest distance several shapes share scores the share of them in its own
    set (the expected accuracy of a random tie-break).
    """
    union = torch.cat([torch.cat([m_rr, m_rs], 1), torch.cat([m_rs.T, m_ss], 1)], 0)
    union = union.clone().fill_diagonal_(torch.inf)
    is_ref = torch.arange(len(union)) < len(m_rr)
    tied = union == union.amin(1, keepdim=True)
    same = is_ref[:, None] == is_ref[None, :]
    return float(((tied & same).sum(1).double() / tied.sum(1)).mean())


def occupancy(points: torch.Tensor, resolution: int = JSD_RESOLUTION) -> torch.Tensor:
    """How many of the points [N, P, 3] lie nearest each point of a ``resolution``^3 grid
    spanning [-0.5, 0.5]^3 (points outside count at the nearest border point): [R^3]
    float64, x-major."""
    cell = ((points + 0.5) * (resolution - 1)).round().clamp(0, resolution - 1).long()
    flat = (cell[..., 0] * resolution + cell[..., 1]) * resolution + cell[..., 2]
    return torch.bincount(flat.flatten().cpu(), minlength=resolution**3).double()


def jsd(gen: torch.Tensor, ref: torch.Tensor, resolution: int = JSD_RESOLUTION) -> float:
    """Jensen-Shannon divergence (natural log, 0..ln 2) between the :func:`occupancy`
    distributions of all points of ``gen`` [N_s, P, 3] and of ``ref`` [N_r, P, 3]."""
    p, q = occupancy(gen, resolution), occupancy(ref, resolution)
    p, q = p / p.sum(), q / q.sum()
    middle = (p + q) / 2
    return 0.5 * (_kl(p, middle) + _kl(q, middle))


def _kl(p: torch.Tensor, q: torch.Tensor) -> float:
    """KL(p || q) in nats of distributions over the same cells, q > 0 wherever p > 0."""
    seen = p > 0
    return float((p[seen] * (p[seen] / q[seen]).log()).sum())


def evaluate(
    gen: torch.Tensor,
    ref: torch.Tensor,
    *,
    emd: str = "approx",
    device: str | torch.device = "cpu",
    on_progress: Callable[[float], None] | None = None,
) -> GenerativeMetrics:
    """MMD, COV and 1-NNA under CD and EMD, and JSD, of generated shapes against references,
    in the reported scales (:data:`SCALES`). ``.as_dict()`` gives the seven keys.

    :param gen: [N_s, P, 3] generated clouds, normalised
        (:func:`mdcore.eval.shapes.load_shapes` does it).
    :param ref: [N_r, P, 3] reference clouds, normalised likewise.
    :param emd: ``approx`` or ``exact`` (see :func:`pairwise_emd`).
    :param device: where the distances are computed.
    :param on_progress: called with the share of the pairwise work each batch did (the
        shares add up to 1; a CD pair and an EMD pair count alike).
    :raises MdError: an unknown ``emd``, unequal point counts or non-finite points.
    """
    if emd not in EMD_METHODS:
        raise MdError(f"unknown EMD method {emd!r}; use {' or '.join(EMD_METHODS)}")
    if gen.shape[1:] != ref.shape[1:] or gen.shape[-1] != 3:
        raise MdError(
            f"both sets need shapes of the same [P, 3] points, got {list(gen.shape[1:])} "
            f"and {list(ref.shape[1:])}"
        )
    if not (bool(torch.isfinite(gen).all()) and bool(torch.isfinite(ref).all())):
        raise MdError("a cloud has NaN or infinite points")
    n_s, n_r = len(gen), len(ref)
    total = 2 * (n_r * n_s + n_r * (n_r - 1) // 2 + n_s * (n_s - 1) // 2)

    def on_pairs(count: int) -> None:
        if on_progress is not None:
            on_progress(count / total)

    cd = [
        pairwise_chamfer(x, y, device=device, on_pairs=on_pairs)
        for x, y in ((ref, gen), (ref, None), (gen, None))
    ]
    em = [
        pairwise_emd(x, y, method=emd, device=device, on_pairs=on_pairs)
        for x, y in ((ref, gen), (ref, None), (gen, None))
    ]
    mmd_cd, cov_cd = mmd_cov(cd[0])
    mmd_emd, cov_emd = mmd_cov(em[0])
    raw = {
        "mmd_cd": mmd_cd,
        "mmd_emd": mmd_emd,
        "cov_cd": cov_cd,
        "cov_emd": cov_emd,
        "nna_cd": one_nna(cd[1], cd[0], cd[2]),
        "nna_emd": one_nna(em[1], em[0], em[2]),
        "jsd": jsd(gen, ref),
    }
    return GenerativeMetrics(**{k: v * SCALES[k][0] for k, v in raw.items()})
