"""Bootstrap intervals: replicates as written-out re-indexings, copies of a shape left out
whole, seeds, and intervals that tell two distributions apart and one distribution not."""

import math

import numpy as np
import pytest
import torch

import mdcore.eval.generative as generative
from mdcore.errors import FieldError, MdError
from mdcore.eval.bootstrap import (
    Interval,
    metric_intervals,
    percentile_bounds,
    replicates,
    share_interval,
)
from mdcore.eval.generative import (
    JSD_RESOLUTION,
    SetDistances,
    draw_distances,
    metrics_of,
    mmd_cov,
    one_nna,
)

KEYS = ["mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "nna_cd", "nna_emd", "jsd"]


def random_distances(seed: int, n_r: int, n_s: int, points: int = 20) -> SetDistances:
    """Distance matrices of no geometry (symmetric within a set, 0 on its diagonal, no
    ties) and occupancy cells among a few grid points, so that counts overlap."""
    g = torch.Generator().manual_seed(seed)

    def within(n: int) -> torch.Tensor:
        m = torch.rand(n, n, generator=g, dtype=torch.float64)
        return (m + m.T).fill_diagonal_(0.0)

    def between() -> torch.Tensor:
        return torch.rand(n_r, n_s, generator=g, dtype=torch.float64)

    cells = torch.randint(0, 12, (n_r + n_s, points), generator=g) * 97  # 12 spread cells
    return SetDistances(
        (between(), within(n_r), within(n_s)),
        (between(), within(n_r), within(n_s)),
        cells[:n_r],
        cells[n_r:],
    )


def metrics_reference(d: SetDistances, ref_index, gen_index) -> list[float]:
    """The seven metrics of a resampled pair of sets, one shape at a time: each drawn
    position a shape, copies of one original never each other's neighbours."""
    refs = [("ref", int(i)) for i in ref_index]
    gens = [("gen", int(j)) for j in gen_index]
    union = refs + gens
    out = []
    for (m_rs, m_rr, m_ss), mmd_scale in ((d.cd, 1e3), (d.emd, 1e2)):

        def dist(a, b, m_rs=m_rs, m_rr=m_rr, m_ss=m_ss):
            (set_a, i), (set_b, j) = a, b
            if set_a == set_b:
                return float((m_rr if set_a == "ref" else m_ss)[i, j])
            return float(m_rs[i, j] if set_a == "ref" else m_rs[j, i])

        nearest_gen = [min(dist(r, s) for s in gens) for r in refs]
        covered = {min(refs, key=lambda r, s=s: dist(s, r)) for s in gens}  # as originals
        correct = 0
        for a in union:
            others = [b for b in union if b != a]  # every copy of a left out
            nearest = min(others, key=lambda b, a=a: dist(a, b))
            correct += nearest[0] == a[0]
        out += [
            mmd_scale * sum(nearest_gen) / len(refs),
            1e2 * sum(r in covered for r in refs) / len(refs),
            1e2 * correct / len(union),
        ]
    p = np.bincount(d.gen_cells[gen_index].flatten().numpy(), minlength=JSD_RESOLUTION**3)
    q = np.bincount(d.ref_cells[ref_index].flatten().numpy(), minlength=JSD_RESOLUTION**3)
    p, q = p / p.sum(), q / q.sum()
    m = (p + q) / 2
    jsd = sum(0.5 * x * math.log(x / y) for a in (p, q) for x, y in zip(a, m, strict=True) if x > 0)
    mmd_cd, cov_cd, nna_cd, mmd_emd, cov_emd, nna_emd = out
    return [mmd_cd, mmd_emd, cov_cd, cov_emd, nna_cd, nna_emd, 1e3 * jsd]


def test_each_replicate_is_a_written_out_reindexing_and_the_interval_their_percentiles():
    d = random_distances(0, 6, 5)
    count = 40
    expected = np.array(
        [metrics_reference(d, r.ref_index, r.gen_index) for r in replicates(1, 6, 5, count, 7)]
    )
    got = [metrics_of(d, r.ref_index, r.gen_index).as_dict() for r in replicates(1, 6, 5, count, 7)]
    assert np.allclose([list(m.values()) for m in got], expected, rtol=1e-12, atol=1e-12)
    assert any(len(set(r.ref_index.tolist())) < 6 for r in replicates(1, 6, 5, count, 7))
    # the interval: the replicates' percentiles, moved so that their median is the value
    value = np.array(metrics_reference(d, torch.arange(6), torch.arange(5)))
    tail = [np.percentile(expected, q, axis=0) for q in (2.5, 97.5)]
    shift = value - np.median(expected, axis=0)
    top = np.array([math.inf, math.inf, 100, 100, 100, 100, 1e3 * math.log(2)])
    low, high = (np.clip(t + shift, 0, top) for t in tail)
    intervals = metric_intervals([d], count, 7)
    assert list(intervals) == KEYS
    for k, key in enumerate(KEYS):
        assert intervals[key].value == pytest.approx(value[k], rel=1e-12)
        assert intervals[key].low == pytest.approx(low[k], rel=1e-12, abs=1e-12)
        assert intervals[key].high == pytest.approx(high[k], rel=1e-12, abs=1e-12)


def test_the_value_is_the_mean_over_draws_and_a_replicate_reads_one_draw():
    draws = [random_distances(1, 5, 4), random_distances(2, 5, 4)]
    mean = np.mean([list(metrics_of(d).as_dict().values()) for d in draws], axis=0)
    intervals = metric_intervals(draws, 30, 0)
    assert [intervals[k].value for k in KEYS] == pytest.approx(list(mean), rel=1e-12)
    picked = {r.draw for r in replicates(2, 5, 4, 30, 0)}
    assert picked == {0, 1}


def test_a_replicate_computes_no_distance(monkeypatch):
    """The matrices are computed once; a replicate only re-indexes them."""
    gen, ref = torch.rand(2, 6, 32, 3) - 0.5, torch.rand(2, 5, 32, 3) - 0.5
    draws = draw_distances(ref, {"gen": gen}, emd="exact")["gen"]

    def refuse(*args, **kwargs):
        raise AssertionError("a distance computed during the bootstrap")

    for name in ("pairwise_chamfer", "pairwise_emd", "chamfer_distances", "_one_way_chamfer"):
        monkeypatch.setattr(generative, name, refuse)
    monkeypatch.setattr(torch, "cdist", refuse)
    intervals = metric_intervals(draws, 200, 0)
    assert all(iv.low <= iv.value <= iv.high for iv in intervals.values())


def position_only_nna(m_rr, m_rs, m_ss, ref_index, gen_index) -> float:
    """1-NNA with a resampled set taken as new shapes, only each position left out: what
    md must not do (a copy at distance 0 is then the nearest neighbour)."""
    drawn = torch.cat([ref_index, len(m_rr) + gen_index])
    union = torch.cat([torch.cat([m_rr, m_rs], 1), torch.cat([m_rs.T, m_ss], 1)], 0)
    union = union[drawn][:, drawn].fill_diagonal_(torch.inf)
    is_ref = torch.arange(len(drawn)) < len(ref_index)
    return float((is_ref[union.argmin(1)] == is_ref).double().mean())


def test_one_nna_leaves_out_every_copy_of_the_shape_it_classifies():
    # references 0 and 1 far apart, generated shape j next to reference j: every shape's
    # nearest neighbour is of the other set
    m_rr = torch.tensor([[0.0, 9.0], [9.0, 0.0]], dtype=torch.float64)
    m_rs = torch.tensor([[1.0, 8.0], [8.0, 1.0]], dtype=torch.float64)
    m_ss = torch.tensor([[0.0, 9.0], [9.0, 0.0]], dtype=torch.float64)
    assert one_nna(m_rr, m_rs, m_ss) == 0.0
    # reference 0 drawn twice, then generated shape 0 drawn twice: a copy is no neighbour
    for drawn, naive in (
        ((torch.tensor([0, 0, 1]), torch.tensor([0, 1])), 2 / 5),
        ((torch.tensor([0, 1]), torch.tensor([0, 0])), 2 / 4),
    ):
        assert one_nna(m_rr, m_rs, m_ss, *drawn) == 0.0
        assert position_only_nna(m_rr, m_rs, m_ss, *drawn) == pytest.approx(naive)


def test_cov_of_a_resampled_set_covers_every_copy_of_a_covered_reference():
    m_rs = torch.tensor([[0.0, 1.0], [2.0, 1.5], [3.0, 3.0]], dtype=torch.float64)
    assert mmd_cov(m_rs) == pytest.approx((1.5, 1 / 3))  # both are nearest reference 0
    mmd, cov = mmd_cov(m_rs, torch.tensor([0, 0, 2]), torch.tensor([1, 1]))
    assert (mmd, cov) == pytest.approx(((1 + 1 + 3) / 3, 2 / 3))  # both copies of 0 covered


def test_an_interval_holds_its_value_and_the_same_seed_gives_the_same_interval():
    draws = [random_distances(3, 8, 7), random_distances(4, 8, 7)]
    first, again = metric_intervals(draws, 100, 5), metric_intervals(draws, 100, 5)
    assert first == again
    assert all(iv.low <= iv.value <= iv.high for iv in first.values())
    assert any(iv.low < iv.high for iv in first.values())
    assert metric_intervals(draws, 100, 6) != first


def test_share_interval_resamples_the_flags():
    flags = [True] * 7 + [False] * 3
    share = share_interval(flags, 500, 0)
    assert share.value == 0.7 and share.low <= 0.7 <= share.high and share.low < share.high
    rng = np.random.default_rng(0)
    means = np.asarray(flags, dtype=float)[rng.integers(10, size=(500, 10))].mean(1)
    assert (share.low, share.high) == tuple(np.percentile(means, [2.5, 97.5]))
    assert share_interval(flags, 500, 0) == share
    assert share_interval([True] * 4, 50, 0) == Interval(1.0, 1.0, 1.0)


def test_intervals_stay_inside_each_metrics_range():
    """A set against itself: MMD 0 and COV 100 at the value, where the replicates (about 63%
    distinct shapes) score worse, so the bias-shifted bounds pass the range and are clipped."""
    d = random_distances(5, 9, 9)
    same = SetDistances(
        (d.cd[1], d.cd[1], d.cd[1]), (d.emd[1], d.emd[1], d.emd[1]), d.ref_cells, d.ref_cells
    )
    intervals = metric_intervals([same], 200, 0)
    for name, iv in intervals.items():
        assert 0.0 <= iv.low <= iv.value <= iv.high <= generative.LIMITS[name], name
    assert intervals["mmd_cd"].low == intervals["mmd_cd"].value == 0.0
    assert intervals["cov_cd"].high == intervals["cov_cd"].value == 100.0


def test_one_replicate_is_enough():
    assert len(replicates(1, 3, 3, 1, 0)) == 1
    assert share_interval([True, False], 1, 0).value == 0.5


def test_refusals():
    with pytest.raises(FieldError, match="bootstrap=0: needs at least 1 replicate"):
        replicates(1, 3, 3, 0, 0)
    with pytest.raises(FieldError, match="bootstrap=0: needs at least 1 replicate; 1000 is"):
        share_interval([True], 0, 0)
    with pytest.raises(MdError, match="no shapes to count"):
        share_interval([], 10, 0)
    with pytest.raises(MdError, match="at least one draw, all of the same two sets"):
        metric_intervals([random_distances(0, 3, 3), random_distances(0, 3, 4)], 10, 0)


def test_percentile_bounds_are_the_2_5th_and_97_5th_percentiles():
    samples = np.arange(1001, dtype=float)[:, None]
    low, high = percentile_bounds(samples)
    assert (low[0], high[0]) == pytest.approx((25.0, 975.0), rel=1e-12)


def ellipsoids(seed: int, n: int, points: int, minor: float) -> torch.Tensor:
    """[n, points, 3] surface points of ellipsoids with semi-axes (0.5, b, c), b and c
    ~ N(minor, 0.02): already normalised to longest side 1 as md eval loads shapes."""
    g = torch.Generator().manual_seed(seed)
    axes = torch.cat(
        [torch.full((n, 1, 1), 0.5), minor + 0.02 * torch.randn(n, 1, 2, generator=g)], 2
    )
    directions = torch.randn(n, points, 3, generator=g)
    return directions / directions.norm(dim=-1, keepdim=True) * axes


def test_two_draws_of_one_distribution_overlap_and_a_shifted_one_does_not():
    n, points = 32, 256
    ref = torch.stack([ellipsoids(1, n, points, 0.30), ellipsoids(11, n, points, 0.30)])
    sets = {
        "a": torch.stack([ellipsoids(2, n, points, 0.30), ellipsoids(12, n, points, 0.30)]),
        "b": torch.stack([ellipsoids(3, n, points, 0.30), ellipsoids(13, n, points, 0.30)]),
        "shifted": torch.stack([ellipsoids(4, n, points, 0.38), ellipsoids(14, n, points, 0.38)]),
    }
    found = draw_distances(ref, sets, emd="exact", emd_points=32)
    intervals = {name: metric_intervals(draws, 300, 0) for name, draws in found.items()}
    for key in ("nna_cd", "mmd_cd"):
        a, b, shifted = (intervals[name][key] for name in ("a", "b", "shifted"))
        assert a.overlaps(b), (key, a, b)
        assert not shifted.overlaps(a), (key, a, shifted)
    assert intervals["shifted"]["nna_cd"].low > 80  # told apart from the references
