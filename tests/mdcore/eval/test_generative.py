"""Generative metrics against direct references: numpy double loops, exact matchings, closed
forms."""

import math

import numpy as np
import pytest
import torch

from mdcore.errors import MdError
from mdcore.eval.emd import EMD_TOLERANCE
from mdcore.eval.generative import (
    JSD_RESOLUTION,
    evaluate,
    jsd,
    mmd_cov,
    occupancy,
    one_nna,
    pairwise_chamfer,
    pairwise_emd,
)
from tests.mdcore.eval.helpers import clouds, emd_reference


def chamfer_reference(x: np.ndarray, y: np.ndarray) -> float:
    d = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    return d.min(1).mean() + d.min(0).mean()


def metrics_reference(
    gen: np.ndarray, ref: np.ndarray, distance=chamfer_reference
) -> tuple[float, float, float]:
    """MMD, COV and 1-NNA under ``distance``, one pair and one shape at a time."""
    union = list(ref) + list(gen)
    is_ref = [True] * len(ref) + [False] * len(gen)
    d = [[distance(x, y) for y in union] for x in union]
    nearest_gen = [min(d[r][len(ref) + s] for s in range(len(gen))) for r in range(len(ref))]
    mmd = sum(nearest_gen) / len(ref)
    covered = set()
    for s in range(len(gen)):
        row = [d[len(ref) + s][r] for r in range(len(ref))]
        covered.add(row.index(min(row)))
    correct = 0
    for k in range(len(union)):
        others = [j for j in range(len(union)) if j != k]
        nearest = min(others, key=lambda j: d[k][j])
        correct += is_ref[nearest] == is_ref[k]
    return mmd, len(covered) / len(ref), correct / len(union)


@pytest.mark.parametrize("method", ["kdtree", "cdist", "auto"])
def test_pairwise_chamfer_equals_brute_force(method):
    a, b = clouds(1, 4, 30), clouds(2, 3, 40)
    expected = [[chamfer_reference(x, y) for y in b.numpy()] for x in a.numpy()]
    block = 30 * 40 * 2  # cdist: two pairs a batch, so the batching is exercised
    got = pairwise_chamfer(a, b, method=method, block=block)
    assert np.allclose(got.numpy(), expected, rtol=1e-10)
    itself = [[chamfer_reference(x, y) for y in a.numpy()] for x in a.numpy()]
    within = pairwise_chamfer(a, method=method, block=block)
    assert np.allclose(within.numpy(), itself, rtol=1e-10, atol=0)
    assert torch.equal(within, within.T) and torch.equal(within.diagonal(), torch.zeros(4))


def test_pairwise_chamfer_reports_its_pairs_and_refuses_an_unknown_method():
    a, b = clouds(1, 4, 30), clouds(2, 3, 40)
    for method in ("kdtree", "cdist"):
        counts = []
        pairwise_chamfer(a, b, method=method, on_pairs=counts.append)
        assert sum(counts) == 12
        counts = []
        pairwise_chamfer(a, method=method, on_pairs=counts.append)
        assert sum(counts) == 6
    with pytest.raises(MdError, match="unknown chamfer method 'fast'; use auto or kdtree or cdist"):
        pairwise_chamfer(a, b, method="fast")


def test_the_emd_matches_the_first_emd_points_and_cd_reads_them_all():
    gen, ref = clouds(21, 4, 48), clouds(22, 3, 48)
    some = evaluate(gen, ref, emd="exact", emd_points=16)
    prefix = evaluate(gen[:, :16], ref[:, :16], emd="exact")
    whole = evaluate(gen, ref, emd="exact")
    assert (some.mmd_emd, some.cov_emd, some.nna_emd) == (
        prefix.mmd_emd,
        prefix.cov_emd,
        prefix.nna_emd,
    )
    assert (some.mmd_cd, some.jsd) == (whole.mmd_cd, whole.jsd)
    assert some.mmd_emd != whole.mmd_emd


def test_cd_metrics_equal_a_direct_computation():
    gen, ref = clouds(3, 7, 32), clouds(4, 6, 32)
    mmd, cov, nna = metrics_reference(gen.numpy(), ref.numpy())
    m_rs, m_rr, m_ss = pairwise_chamfer(ref, gen), pairwise_chamfer(ref), pairwise_chamfer(gen)
    assert mmd_cov(m_rs) == pytest.approx((mmd, cov), rel=1e-10)
    assert one_nna(m_rr, m_rs, m_ss) == pytest.approx(nna, rel=1e-10)
    metrics = evaluate(gen, ref)
    assert metrics.mmd_cd == pytest.approx(1e3 * mmd, rel=1e-10)
    assert metrics.cov_cd == pytest.approx(1e2 * cov, rel=1e-10)
    assert metrics.nna_cd == pytest.approx(1e2 * nna, rel=1e-10)
    assert set(metrics.as_dict()) == {
        "mmd_cd",
        "mmd_emd",
        "cov_cd",
        "cov_emd",
        "nna_cd",
        "nna_emd",
        "jsd",
    }


def test_emd_metrics_equal_a_direct_computation():
    gen, ref = clouds(13, 5, 24), clouds(14, 4, 24)
    mmd, cov, nna = metrics_reference(gen.numpy(), ref.numpy(), emd_reference)
    metrics = evaluate(gen, ref, emd="exact")
    assert metrics.mmd_emd == pytest.approx(1e2 * mmd, rel=1e-10)
    assert metrics.cov_emd == pytest.approx(1e2 * cov, rel=1e-10)
    assert metrics.nna_emd == pytest.approx(1e2 * nna, rel=1e-10)


def test_mmd_and_cov_read_each_reference_against_the_generated_shapes():
    # both generated shapes are nearest reference 0, while each reference is nearest a
    # different generated shape: COV is 1/2, not 1
    m_rs = torch.tensor([[0.0, 1.0], [2.0, 1.5]])
    assert mmd_cov(m_rs) == (0.75, 0.5)


@pytest.mark.parametrize("emd", ["approx", "exact"])
def test_evaluate_reports_progress_shares_that_add_up_to_one(emd):
    shares = []
    evaluate(clouds(15, 3, 16), clouds(16, 4, 16), emd=emd, on_progress=shares.append)
    assert len(shares) >= 6 and all(share > 0 for share in shares)
    assert sum(shares) == pytest.approx(1.0, rel=1e-12)


def test_evaluate_refuses_sets_it_cannot_compare():
    x = clouds(17, 2, 16)
    with pytest.raises(MdError, match="unknown EMD method 'fast'; use approx or exact"):
        evaluate(x, x, emd="fast")
    with pytest.raises(MdError, match=r"same \[P, 3\] points, got ref \[8, 3\], gen \[16, 3\]"):
        evaluate(x, x[:, :8])
    with pytest.raises(MdError, match=r"got ref \[16, 2\], gen \[16, 2\]"):
        evaluate(x[..., :2], x[..., :2])
    bad = x.clone()
    bad[1, 3, 0] = torch.nan
    for gen, ref in ((x, bad), (bad, x)):
        with pytest.raises(MdError, match="^a cloud has NaN or infinite points$"):
            evaluate(gen, ref)


def test_pairwise_emd_methods_agree_and_fill_symmetric_matrices():
    a, b = clouds(6, 3, 64, torch.float32), clouds(7, 2, 64, torch.float32)
    approx, exact = pairwise_emd(a, b), pairwise_emd(a, b, method="exact")
    expected = [[emd_reference(x, y) for y in b.double().numpy()] for x in a.double().numpy()]
    assert np.allclose(exact.numpy(), expected, rtol=1e-12, atol=0)
    assert torch.allclose(approx, exact, rtol=EMD_TOLERANCE, atol=1e-6)
    itself = pairwise_emd(a)
    assert torch.equal(itself, itself.T) and torch.equal(itself.diagonal(), torch.zeros(3))
    with pytest.raises(MdError, match="same number of points per shape, got 64 and 32"):
        pairwise_emd(a, b[:, :32])
    with pytest.raises(MdError, match="unknown EMD method 'fast'; use approx or exact"):
        pairwise_emd(a, b, method="fast")


def test_identical_sets_are_fully_covered_at_distance_zero():
    x = clouds(8, 8, 64, torch.float32)
    metrics = evaluate(x, x.clone())
    assert metrics.mmd_cd == pytest.approx(0.0, abs=1e-6)
    assert metrics.mmd_emd == pytest.approx(0.0, abs=1e-3)
    assert metrics.cov_cd == metrics.cov_emd == 100.0
    # each shape's nearest neighbour is its copy in the other set: a copied set scores 0%
    assert metrics.nna_cd == metrics.nna_emd == 0.0
    assert metrics.jsd == 0.0


def test_two_draws_of_one_distribution_are_hard_to_tell_apart():
    metrics = evaluate(clouds(9, 16, 64, torch.float32), clouds(10, 16, 64, torch.float32))
    assert 30.0 < metrics.nna_cd < 70.0
    assert 30.0 < metrics.nna_emd < 70.0


def test_well_separated_sets_are_told_apart():
    gen = clouds(11, 5, 64, torch.float32) * 0.3 + torch.tensor([0.3, 0.0, 0.0])
    ref = clouds(12, 6, 64, torch.float32) * 0.3 - torch.tensor([0.3, 0.0, 0.0])
    metrics = evaluate(gen, ref)
    assert metrics.nna_cd == metrics.nna_emd == 100.0
    assert metrics.jsd == pytest.approx(1e3 * math.log(2), rel=1e-9)


def test_one_nna_scores_a_tie_as_its_expected_accuracy():
    # shape 0 (a reference) is as near to the other reference as to the generated shape
    m_rr = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    m_rs = torch.tensor([[1.0], [5.0]])
    m_ss = torch.tensor([[0.0]])
    # shape 0: half right; shape 1: right (nearest is shape 0); shape 2: wrong (shape 0)
    assert one_nna(m_rr, m_rs, m_ss) == pytest.approx((0.5 + 1 + 0) / 3)


def test_jsd_of_a_set_with_itself_is_zero_and_of_disjoint_sets_ln_2():
    x = torch.rand(4, 100, 3) - 0.5
    assert jsd(x, x) == 0.0
    left, right = x * torch.tensor([0.4, 1.0, 1.0]) - torch.tensor([0.3, 0.0, 0.0]), x * 0.4 + 0.3
    assert jsd(left, right) == pytest.approx(math.log(2), rel=1e-12)


def nearest_grid_counts(points: np.ndarray, resolution: int) -> np.ndarray:
    """[R, R, R] counts of points at their nearest grid point, by a search over each axis."""
    axis = np.linspace(-0.5, 0.5, resolution)
    cells = np.abs(points[..., None] - axis).argmin(-1).reshape(-1, 3)
    counts = np.zeros((resolution,) * 3)
    np.add.at(counts, tuple(cells.T), 1)
    return counts


@pytest.mark.parametrize("resolution", [5, JSD_RESOLUTION])
def test_occupancy_and_jsd_equal_a_nearest_grid_point_search(resolution):
    g = torch.Generator().manual_seed(resolution)
    gen = torch.rand(3, 200, 3, generator=g, dtype=torch.float64) * 1.2 - 0.6
    ref = torch.rand(2, 200, 3, generator=g, dtype=torch.float64) * 0.8 - 0.5
    p, q = (nearest_grid_counts(x.numpy(), resolution) for x in (gen, ref))
    assert np.array_equal(occupancy(gen, resolution).numpy(), p.flatten())  # x-major
    p, q = p / p.sum(), q / q.sum()
    m = (p + q) / 2
    kl = [np.sum(a[a > 0] * np.log(a[a > 0] / m[a > 0])) for a in (p, q)]
    assert jsd(gen, ref, resolution) == pytest.approx(0.5 * sum(kl), rel=1e-10)


def test_occupancy_counts_each_point_at_its_nearest_grid_point():
    step = 1 / (JSD_RESOLUTION - 1)
    points = torch.tensor([[[-0.5, -0.5, -0.5], [-0.5 + 0.9 * step, -0.5, -0.5], [0.7, 0.5, 0.5]]])
    counts = occupancy(points)
    assert counts.sum() == 3 and counts[0] == 1
    assert counts[JSD_RESOLUTION**2] == 1  # x-major: one step along x
    assert counts[-1] == 1  # outside the cube: counted at the border
