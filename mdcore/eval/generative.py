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

Resampled sets. The metrics also read a set resampled with replacement (the bootstrap of
:mod:`mdcore.eval.bootstrap`) as index vectors into the distance matrices, so no distance is
computed again. A shape drawn twice is one shape: 1-NNA's leave-one-out leaves out every copy
of the shape classified, not only its own position (else a copy, at distance 0, would be its
nearest neighbour and always of its own set); COV counts a reference covered when the
original shape is the nearest of some generated shape, so each copy of it counts as covered.

:func:`evaluate` reports the numbers in the scales of published tables (:data:`SCALES`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass

import numpy as np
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

#: metric -> the largest value it can take in its reported scale (the least is 0 for all)
LIMITS: dict[str, float] = {
    "mmd_cd": math.inf,
    "mmd_emd": math.inf,
    "cov_cd": 100.0,
    "cov_emd": 100.0,
    "nna_cd": 100.0,
    "nna_emd": 100.0,
    "jsd": 1e3 * math.log(2),
}

#: how :func:`pairwise_chamfer` finds nearest points: scipy's KD-tree on the CPU, all
#: distances by torch on the device, or whichever suits the device
CHAMFER_METHODS = ("auto", "kdtree", "cdist")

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
    method: str = "auto",
    device: str | torch.device = "cpu",
    block: int = BLOCK,
    on_pairs: Callable[[float], None] | None = None,
) -> torch.Tensor:
    """CD between every shape of ``a`` [N_a, P, 3] and every shape of ``b`` [N_b, Q, 3]
    (``b`` None: ``a`` with itself): [N_a, N_b] float64 on the CPU.

    :param method: ``kdtree``: exact nearest points by scipy's KD-tree, on the CPU (a pair of
        2048-point clouds in about 4 ms on a busy 2-core CPU, against 50-100 ms for all
        distances there);
        ``cdist``: all P x Q distances by torch on ``device``, ``block`` of them at a time
        at most; ``auto``: ``kdtree`` when ``device`` is the CPU, else ``cdist``.
    :param on_pairs: called with the number of pairs each batch computed (a KD-tree's
        batch, one direction of its pairs, counts half a pair each).
    :raises MdError: an unknown method.
    """
    if method not in CHAMFER_METHODS:
        raise MdError(f"unknown chamfer method {method!r}; use {' or '.join(CHAMFER_METHODS)}")
    if method == "kdtree" or (method == "auto" and torch.device(device).type == "cpu"):
        return _pairwise_chamfer_kdtree(a, b, on_pairs)
    a = a.to(device)
    b = None if b is None else b.to(device)
    per_batch = max(1, block // (a.shape[1] * (a if b is None else b).shape[1]))
    return _pairwise(a, b, chamfer_distances, per_batch, on_pairs)


def _pairwise_chamfer_kdtree(
    a: torch.Tensor, b: torch.Tensor | None, on_pairs: Callable[[float], None] | None
) -> torch.Tensor:
    """:func:`pairwise_chamfer` by KD-trees: CD(a_i, b_j) = the mean squared distance from
    a_i's points to b_j's tree plus the same from b_j's points to a_i's tree."""
    x = a.detach().cpu().double().numpy()
    if b is None:
        # each unordered pair is two of the N * N one-way queries (the diagonal's are 0)
        one_way = _one_way_chamfer(x, x, on_pairs, (len(x) - 1) / 2)
        return (one_way + one_way.T).fill_diagonal_(0.0)
    y = b.detach().cpu().double().numpy()
    into_a = _one_way_chamfer(x, y, on_pairs, len(y) / 2)  # [N_a, N_b]: b's points to a's trees
    into_b = _one_way_chamfer(y, x, on_pairs, len(x) / 2)  # [N_b, N_a]
    return into_a + into_b.T


def _one_way_chamfer(
    trees_of: np.ndarray,
    queries: np.ndarray,
    on_pairs: Callable[[float], None] | None,
    pairs_per_tree: float,
) -> torch.Tensor:
    """[N_t, N_q] float64: the mean squared distance from each point of ``queries[j]``
    [P, 3] to its nearest point of ``trees_of[i]`` [Q, 3]; one KD-tree query of all the
    queries' points per tree, so Python loops over trees only."""
    from scipy.spatial import cKDTree

    flat = queries.reshape(-1, 3)
    out = torch.empty(len(trees_of), len(queries), dtype=torch.float64)
    for i, cloud in enumerate(trees_of):
        distance, _ = cKDTree(cloud).query(flat)
        out[i] = torch.from_numpy(np.square(distance).reshape(len(queries), -1).mean(1))
        if on_pairs is not None:
            on_pairs(pairs_per_tree)
    return out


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


def mmd_cov(
    m_rs: torch.Tensor,
    ref_index: torch.Tensor | None = None,
    gen_index: torch.Tensor | None = None,
) -> tuple[float, float]:
    """``(MMD, COV)`` from the distances ``m_rs`` [N_r, N_s] of references to generated
    shapes: the mean distance of each reference to its nearest generated shape, and the
    share (0..1) of references nearest to at least one generated shape (ties: the first).

    :param ref_index: the references of a resampled set, as indices into ``m_rs``'s rows
        (repeats allowed); None: each reference once. :param gen_index: the same for the
        generated shapes, into its columns. A reference drawn twice is covered, both times,
        when it is the nearest reference of some generated shape.
    """
    ref_index = torch.arange(m_rs.shape[0]) if ref_index is None else ref_index
    gen_index = torch.arange(m_rs.shape[1]) if gen_index is None else gen_index
    m = m_rs[ref_index][:, gen_index]
    mmd = float(m.amin(1).mean())
    nearest = ref_index[m.argmin(0)]  # each generated shape's nearest reference, as drawn
    return mmd, float(torch.isin(ref_index, nearest).double().mean())


def one_nna(
    m_rr: torch.Tensor,
    m_rs: torch.Tensor,
    m_ss: torch.Tensor,
    ref_index: torch.Tensor | None = None,
    gen_index: torch.Tensor | None = None,
) -> float:
    """Leave-one-out 1-NN accuracy (0..1) on the union of references and generated shapes.

    :param m_rr: [N_r, N_r] distances among references.
    :param m_rs: [N_r, N_s] distances of references to generated shapes.
    :param m_ss: [N_s, N_s] distances among generated shapes.
    :param ref_index: the references of a resampled set, indices into ``m_rr`` (repeats
        allowed); None: each once. :param gen_index: the same for the generated shapes.

    A shape drawn more than once is left out whole: every copy of the shape being classified
    is excluded from its neighbours. A shape whose nearest distance several shapes share
    scores the share of them in its own set (the expected accuracy of a random tie-break).
    """
    n_r = len(m_rr)
    ref_index = torch.arange(n_r) if ref_index is None else ref_index
    gen_index = torch.arange(len(m_ss)) if gen_index is None else gen_index
    union = torch.cat([torch.cat([m_rr, m_rs], 1), torch.cat([m_rs.T, m_ss], 1)], 0)
    # infinite self-distance before re-indexing: it lands on every pair of copies of a shape
    union = union.clone().fill_diagonal_(torch.inf)
    drawn = torch.cat([ref_index, n_r + gen_index])
    union = union[drawn][:, drawn]
    is_ref = torch.arange(len(drawn)) < len(ref_index)
    tied = union == union.amin(1, keepdim=True)
    same = is_ref[:, None] == is_ref[None, :]
    return float(((tied & same).sum(1).double() / tied.sum(1)).mean())


def occupancy_cells(points: torch.Tensor, resolution: int = JSD_RESOLUTION) -> torch.Tensor:
    """The grid point nearest each point [N, P, 3] of a ``resolution``^3 grid spanning
    [-0.5, 0.5]^3 (points outside: the nearest border point), as a flat x-major index:
    [N, P] int64 on the CPU."""
    cell = ((points + 0.5) * (resolution - 1)).round().clamp(0, resolution - 1).long()
    return ((cell[..., 0] * resolution + cell[..., 1]) * resolution + cell[..., 2]).cpu()


def cell_counts(
    cells: torch.Tensor, index: torch.Tensor | None = None, resolution: int = JSD_RESOLUTION
) -> torch.Tensor:
    """How many points of the shapes ``cells`` [N, P] (of :func:`occupancy_cells`) lie at
    each grid point: [R^3] float64; ``index``: the shapes of a resampled set (repeats
    count again), None: each once."""
    drawn = cells if index is None else cells[index]
    return torch.bincount(drawn.flatten(), minlength=resolution**3).double()


def occupancy(points: torch.Tensor, resolution: int = JSD_RESOLUTION) -> torch.Tensor:
    """How many of the points [N, P, 3] lie nearest each point of a ``resolution``^3 grid
    spanning [-0.5, 0.5]^3 (points outside count at the nearest border point): [R^3]
    float64, x-major."""
    return cell_counts(occupancy_cells(points, resolution), resolution=resolution)


def jsd(gen: torch.Tensor, ref: torch.Tensor, resolution: int = JSD_RESOLUTION) -> float:
    """Jensen-Shannon divergence (natural log, 0..ln 2) between the :func:`occupancy`
    distributions of all points of ``gen`` [N_s, P, 3] and of ``ref`` [N_r, P, 3]."""
    return jsd_of_counts(occupancy(gen, resolution), occupancy(ref, resolution))


def jsd_of_counts(p: torch.Tensor, q: torch.Tensor) -> float:
    """Jensen-Shannon divergence (natural log) between two histograms over the same cells."""
    p, q = p / p.sum(), q / q.sum()
    middle = (p + q) / 2
    return 0.5 * (_kl(p, middle) + _kl(q, middle))


def _kl(p: torch.Tensor, q: torch.Tensor) -> float:
    """KL(p || q) in nats of distributions over the same cells, q > 0 wherever p > 0."""
    seen = p > 0
    return float((p[seen] * (p[seen] / q[seen]).log()).sum())


@dataclass(frozen=True)
class SetDistances:
    """All the seven metrics of one point draw read, for any resampling of the two sets:
    the distance matrices (float64, CPU) and each shape's occupancy cells.

    :ivar cd: ``(m_rs [N_r, N_s], m_rr [N_r, N_r], m_ss [N_s, N_s])`` under CD.
    :ivar emd: the same under EMD.
    :ivar ref_cells: [N_r, P] of :func:`occupancy_cells`. :ivar gen_cells: [N_s, P].
    """

    cd: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    emd: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    ref_cells: torch.Tensor
    gen_cells: torch.Tensor

    @property
    def sizes(self) -> tuple[int, int]:
        """``(N_r, N_s)``."""
        return len(self.ref_cells), len(self.gen_cells)


def metrics_of(
    d: SetDistances,
    ref_index: torch.Tensor | None = None,
    gen_index: torch.Tensor | None = None,
) -> GenerativeMetrics:
    """The seven metrics, in the reported scales, of the sets ``d`` describes, or of a
    resampling of them (``ref_index`` [n_r], ``gen_index`` [n_s] int64, repeats allowed;
    None: each shape once): re-indexing only, no distance computed."""
    mmd_cd, cov_cd = mmd_cov(d.cd[0], ref_index, gen_index)
    mmd_emd, cov_emd = mmd_cov(d.emd[0], ref_index, gen_index)
    m_rs, m_rr, m_ss = d.cd
    e_rs, e_rr, e_ss = d.emd
    raw = {
        "mmd_cd": mmd_cd,
        "mmd_emd": mmd_emd,
        "cov_cd": cov_cd,
        "cov_emd": cov_emd,
        "nna_cd": one_nna(m_rr, m_rs, m_ss, ref_index, gen_index),
        "nna_emd": one_nna(e_rr, e_rs, e_ss, ref_index, gen_index),
        "jsd": jsd_of_counts(
            cell_counts(d.gen_cells, gen_index), cell_counts(d.ref_cells, ref_index)
        ),
    }
    return GenerativeMetrics(**{k: v * SCALES[k][0] for k, v in raw.items()})


def _check_sets(sets: Mapping[str, torch.Tensor], emd: str) -> None:
    """:raises MdError: an unknown ``emd``, points not [P, 3] alike in every set, or
    non-finite points."""
    if emd not in EMD_METHODS:
        raise MdError(f"unknown EMD method {emd!r}; use {' or '.join(EMD_METHODS)}")
    shapes = {name: list(x.shape[-2:]) for name, x in sets.items()}
    if len({str(s) for s in shapes.values()}) > 1 or any(s[-1] != 3 for s in shapes.values()):
        found = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
        raise MdError(f"the sets need shapes of the same [P, 3] points, got {found}")
    if not all(bool(torch.isfinite(x).all()) for x in sets.values()):
        raise MdError("a cloud has NaN or infinite points")


def draw_distances(
    ref: torch.Tensor,
    gens: Mapping[str, torch.Tensor],
    *,
    emd: str = "approx",
    emd_points: int | None = None,
    device: str | torch.device = "cpu",
    on_progress: Callable[[float], None] | None = None,
) -> dict[str, list[SetDistances]]:
    """The :class:`SetDistances` of each set of ``gens`` against ``ref``, per point draw.

    :param ref: [K, N_r, P, 3] K point draws of the references, normalised
        (:func:`mdcore.eval.shapes.load_draws` gives them).
    :param gens: name -> [K, N_s, P, 3] draws of a set to compare with ``ref`` (the
        generated shapes; also an oracle set of real shapes). The references' own distances
        are computed once per draw and shared.
    :param emd: ``approx`` or ``exact`` (see :func:`pairwise_emd`).
    :param emd_points: match only the first this many points of each cloud by EMD (a
        uniform random subset: the loaders give points in random order); None: all.
    :param device: where the distances are computed.
    :param on_progress: called with the share of the pairwise work each batch did (the
        shares add up to 1; a CD pair and an EMD pair count alike).
    :raises MdError: an unknown ``emd``, unequal point counts or non-finite points.
    """
    _check_sets({"ref": ref, **gens}, emd)
    n_r = ref.shape[1]
    pairs = n_r * (n_r - 1) // 2 + sum(
        n_r * g.shape[1] + g.shape[1] * (g.shape[1] - 1) // 2 for g in gens.values()
    )
    total = 2 * len(ref) * pairs

    def on_pairs(count: float) -> None:
        if on_progress is not None:
            on_progress(count / total)

    def distances(x: torch.Tensor, y: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        cd = pairwise_chamfer(x, y, device=device, on_pairs=on_pairs)
        x, y = x[:, :emd_points], None if y is None else y[:, :emd_points]
        return cd, pairwise_emd(x, y, method=emd, device=device, on_pairs=on_pairs)

    out: dict[str, list[SetDistances]] = {name: [] for name in gens}
    for k, ref_k in enumerate(ref):
        cd_rr, emd_rr = distances(ref_k, None)
        ref_cells = occupancy_cells(ref_k)
        for name, gen in gens.items():
            cd_rs, emd_rs = distances(ref_k, gen[k])
            cd_ss, emd_ss = distances(gen[k], None)
            out[name].append(
                SetDistances(
                    (cd_rs, cd_rr, cd_ss),
                    (emd_rs, emd_rr, emd_ss),
                    ref_cells,
                    occupancy_cells(gen[k]),
                )
            )
    return out


def evaluate(
    gen: torch.Tensor,
    ref: torch.Tensor,
    *,
    emd: str = "approx",
    emd_points: int | None = None,
    device: str | torch.device = "cpu",
    on_progress: Callable[[float], None] | None = None,
) -> GenerativeMetrics:
    """MMD, COV and 1-NNA under CD and EMD, and JSD, of generated shapes against references,
    in the reported scales (:data:`SCALES`). ``.as_dict()`` gives the seven keys.

    :param gen: [N_s, P, 3] generated clouds, normalised
        (:func:`mdcore.eval.shapes.load_shapes` does it).
    :param ref: [N_r, P, 3] reference clouds, normalised likewise.
    :param emd: ``approx`` or ``exact`` (see :func:`pairwise_emd`).
    :param emd_points: the EMD matches the first this many points of each cloud; None: all.
    :param device: where the distances are computed.
    :param on_progress: called with the share of the pairwise work each batch did (the
        shares add up to 1; a CD pair and an EMD pair count alike).
    :raises MdError: an unknown ``emd``, unequal point counts or non-finite points.
    """
    found = draw_distances(
        ref[None],
        {"gen": gen[None]},
        emd=emd,
        emd_points=emd_points,
        device=device,
        on_progress=on_progress,
    )
    return metrics_of(found["gen"][0])
