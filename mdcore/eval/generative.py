"""Generative metrics between two sets of shapes: MMD, COV and 1-NNA under CD and EMD, and JSD.

The definitions are PointFlow's (Yang et al. 2019, ``compute_all_metrics`` and
``jsd_between_point_cloud_sets``), the ones MeshDiffusion's and most shape-generation tables
report:

* a shape is a cloud of P points, normalised first (bounding-box centre at the origin,
  longest side 1: :func:`normalise`); a mesh has its vertices normalised, then is sampled
  uniformly by area;
* CD(x, y): the mean squared distance from each point of x to its nearest point of y, plus the
  same from y to x (a sum of the two means);
* EMD(x, y): the mean Euclidean distance between matched points under the bijection x -> y of
  least total distance (``exact``: the Hungarian method; ``approx``: an auction, within
  :data:`EMD_TOLERANCE` of it, see :func:`auction`);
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

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import MdError, one_line
from mdcore.geometry.mesh_io import READ_FORMATS, load_mesh
from mdcore.geometry.surface_points import sample_surface_faces

#: what a folder's shapes may be: the meshes md reads, and point clouds saved by numpy.save
SHAPE_SUFFIXES: tuple[str, ...] = (*READ_FORMATS, ".npy")

#: grid points per axis of the JSD's occupancy grid, spanning [-0.5, 0.5]
JSD_RESOLUTION = 28

#: most distances one batch of pairs holds at once (CD: P * P per pair; bounds memory)
BLOCK = 2**25

#: the approximate EMD exceeds the exact one by at most this share (see :func:`auction`)
EMD_TOLERANCE = 0.01

#: the auction's smallest increment, as a share of the largest cost: it ends the auction on
#: identical clouds (where the lower bound is 0) and stays far above float32 rounding
AUCTION_FLOOR = 1e-5

EMD_METHODS = ("approx", "exact")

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


def bounding_box_frame(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(centre [..., 1, 3], scale [..., 1, 1])`` such that ``(points - centre) * scale`` has
    its bounding box centred at the origin and a longest side of 1.

    :param points: [P, 3] or [N, P, 3] (each shape its own box).
    :raises MdError: all points of a shape coincide (there is nothing to scale).
    """
    lo, hi = points.amin(-2, keepdim=True), points.amax(-2, keepdim=True)
    longest = (hi - lo).amax(-1, keepdim=True)
    if not bool((longest > 0).all()):
        raise MdError("all points coincide, so the shape cannot be scaled to longest side 1")
    return (lo + hi) / 2, 1 / longest


def normalise(points: torch.Tensor) -> torch.Tensor:
    """``points`` [P, 3] or [N, P, 3] moved and scaled, each shape alike on all axes, so that
    its bounding box is centred at the origin with longest side 1 (inside [-0.5, 0.5]^3).

    :raises MdError: all points of a shape coincide.
    """
    centre, scale = bounding_box_frame(points)
    return (points - centre) * scale


def find_shapes(folder: str | Path) -> list[Path]:
    """Every mesh and ``.npy`` cloud under ``folder`` (recursively), sorted by path; other
    files (records, previews, logs) are left alone.

    :raises MdError: ``folder`` is not a folder or holds no shape.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MdError(f"{folder}: not a folder; give a folder of meshes or .npy point clouds")
    found = sorted(
        p for p in folder.rglob("*") if p.suffix.lower() in SHAPE_SUFFIXES and p.is_file()
    )
    if not found:
        raise MdError(
            f"{folder}: no shapes in it; put meshes ({' '.join(READ_FORMATS)}) or .npy point "
            "clouds of shape [N, 3] there"
        )
    return found


def load_shapes(
    paths: Sequence[Path],
    points: int,
    *,
    seed: int = 0,
    on_shape: Callable[[], None] | None = None,
) -> torch.Tensor:
    """The shape files ``paths`` (see :func:`find_shapes`) as normalised clouds:
    [N, points, 3] float32.

    One generator seeded with ``seed`` draws for the shapes in order, so the same files and
    seed give the same clouds (a folder compared with itself gives identical sets).

    :param on_shape: called after each shape.
    :raises MdError: naming the file: unreadable, no faces, too few points, not [N, 3].
    """
    generator = torch.Generator().manual_seed(seed)
    clouds = []
    for path in paths:
        clouds.append(shape_points(path, points, generator))
        if on_shape is not None:
            on_shape()
    return torch.stack(clouds)


def shape_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    """[points, 3] float32 of one shape file, normalised: a mesh sampled by area, or a
    ``.npy`` cloud subsampled without replacement (taken whole when it has ``points``)."""
    if path.suffix.lower() == ".npy":
        return _cloud_points(path, points, generator)
    return _mesh_points(path, points, generator)


def _mesh_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    mesh = load_mesh(path, normalize=False)
    # the box of the vertices faces use: a stray unreferenced vertex must not shrink the shape
    centre, scale = bounding_box_frame(mesh.verts[mesh.faces.unique()])
    return sample_surface_faces((mesh.verts - centre) * scale, mesh.faces, points, generator)[0]


def _cloud_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, ... by cause
        raise MdError(f"{path}: unreadable .npy file ({one_line(exc)})") from None
    if array.ndim != 2 or array.shape[1] != 3 or array.dtype.kind not in "iuf":
        raise MdError(
            f"{path}: expected a point cloud of shape [N, 3], got {array.dtype} {list(array.shape)}"
        )
    if not np.isfinite(array).all():
        raise MdError(f"{path}: the cloud has NaN or infinite coordinates")
    if len(array) < points:
        raise MdError(
            f"{path}: {len(array)} points, fewer than the {points} asked for; "
            f"ask for {len(array)} or fewer (--points {len(array)})"
        )
    try:
        cloud = normalise(torch.as_tensor(array, dtype=torch.float64)).float()
    except MdError as exc:
        raise MdError(f"{path}: {exc}") from None
    if len(cloud) > points:
        cloud = cloud[torch.randperm(len(cloud), generator=generator)[:points]]
    return cloud


def chamfer_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """CD of each pair: ``x`` [B, P, 3] and ``y`` [B, Q, 3] -> [B] (squared distances)."""
    # the direct path: the matmul one loses the small distances to cancellation
    d = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist").square()
    return d.amin(2).mean(1) + d.amin(1).mean(1)


def emd_exact(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """EMD of each pair by the Hungarian method (scipy, on the CPU, float64):
    ``x``, ``y`` [B, P, 3] -> [B]. Cubic in P: about a second a pair at P = 2048."""
    from scipy.optimize import linear_sum_assignment

    costs = []
    for p, q in zip(x.detach().cpu().double(), y.detach().cpu().double(), strict=True):
        cost = torch.cdist(p, q, compute_mode="donot_use_mm_for_euclid_dist").numpy()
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

    :param gen: [N_s, P, 3] generated clouds, normalised (:func:`load_shapes` does it).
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
