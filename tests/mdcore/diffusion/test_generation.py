"""Rounding, refinement and extraction around the generation loop (numpy and torch)."""

import numpy as np
import pytest
import torch

from md_plugins.extractors.marching_tets_extractor import MarchingTets
from md_plugins.grids.bcc import build
from md_plugins.samplers.ddim import DDIMSampler
from mdcore.diffusion.generation import grids_to_meshes, round_sdf, sample_grids, seeded_noise
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.geometry.cleanup import CleanupConfig
from mdcore.geometry.marching_tets_numpy import extract_numpy

GRID = build(8)


def ball_predictor(grid):
    """The exact eps for data that is one ball (sdf -1 inside radius 0.3, offsets 0): the
    generation loop then has a known answer."""
    schedule = NoiseSchedule()
    x0 = np.zeros((grid.num_verts, 4), np.float32)
    x0[:, 0] = np.where(np.linalg.norm(grid.verts, axis=1) < 0.3, -1.0, 1.0)

    def predict(x, t):
        target = np.broadcast_to(x0, x.shape)
        if isinstance(x, torch.Tensor):
            return schedule.x0_to_eps(x, t, torch.tensor(target, dtype=x.dtype))
        return schedule.x0_to_eps(x, t, target.astype(x.dtype))

    return predict, x0


def sampler(steps=10):
    s = DDIMSampler(NoiseSchedule())
    s.set_timesteps(steps)
    return s


def test_round_sdf_gives_signs_and_keeps_offsets():
    x = np.array([[[-0.2, 0.1, 0.2, 0.3], [0.0, -0.5, 0.0, 1.0], [3.0, 0, 0, 0]]], np.float32)
    rounded = round_sdf(x)
    assert rounded[..., 0].tolist() == [[-1.0, 1.0, 1.0]]  # 0 counts as outside
    np.testing.assert_array_equal(rounded[..., 1:], x[..., 1:])
    assert rounded.dtype == np.float32
    torch.testing.assert_close(round_sdf(torch.from_numpy(x)), torch.from_numpy(rounded))


def test_seeded_noise_depends_on_the_seed_alone():
    a, a_refine, a_streams = seeded_noise([3, 4], GRID.num_verts)
    b, _, b_streams = seeded_noise([4], GRID.num_verts)
    np.testing.assert_array_equal(a[1], b[0])  # batch-independent
    assert a.dtype == np.float32 and a.shape == (2, GRID.num_verts, 4)
    assert not np.allclose(a, a_refine)
    # later draws continue each sample's own stream, for numpy and torch alike
    later_a = a_streams.standard_normal((2, 5), torch.zeros(()))
    later_b = b_streams.standard_normal((1, 5), np.zeros((), np.float32))
    np.testing.assert_array_equal(later_a[1].numpy(), later_b[0])
    assert later_b.dtype == np.float32 and not np.allclose(later_a[0].numpy(), later_a[1].numpy())


def test_refinement_never_changes_the_signs_it_was_given():
    rng = np.random.default_rng(0)

    def noisy(x, t):  # a model that is wrong in a sign-changing way, so signs are not trivial
        return 0.7 * x + 0.1 * np.sin(7 * x + t[:, None, None] / 100)

    x_T, x_R, _ = seeded_noise([0, 1, 2], GRID.num_verts)
    plain = sample_grids(noisy, sampler(), x_T)
    refined = sample_grids(noisy, sampler(), x_T, refine_noise=x_R, generator=rng)
    assert set(np.unique(plain[..., 0])) == {-1.0, 1.0}
    np.testing.assert_array_equal(refined[..., 0], plain[..., 0])
    assert not np.allclose(refined[..., 1:], plain[..., 1:])  # the offsets were regenerated


def test_an_exact_model_generates_its_one_shape_in_numpy_and_torch():
    predict, x0 = ball_predictor(GRID)
    x_T, x_R, _ = seeded_noise([5], GRID.num_verts)
    for x_start, x_refine in ((x_T, x_R), (torch.from_numpy(x_T), torch.from_numpy(x_R))):
        x = sample_grids(predict, sampler(), x_start, refine_noise=x_refine)
        x = np.asarray(x)
        np.testing.assert_array_equal(x[0, :, 0], x0[:, 0])
        np.testing.assert_allclose(x[0, :, 1:], 0.0, atol=1e-4)


@pytest.mark.parametrize("cleanup", [None, CleanupConfig()])
def test_grids_to_meshes_is_the_same_with_either_extractor(cleanup):
    predict, x0 = ball_predictor(GRID)
    x = np.stack([x0, np.abs(x0)])  # a ball, and a grid with no surface (all outside)
    x[0, :, 1:] = np.random.default_rng(1).uniform(-0.3, 0.3, (GRID.num_verts, 3))
    numpy_meshes = grids_to_meshes(GRID, x, extract_numpy, deform_scale=1.0, cleanup=cleanup)
    torch_meshes = grids_to_meshes(
        GRID, torch.from_numpy(x), MarchingTets().extract, deform_scale=1.0, cleanup=cleanup
    )
    assert numpy_meshes[0].num_faces > 50 and numpy_meshes[1].is_empty
    for a, b in zip(numpy_meshes, torch_meshes, strict=True):
        np.testing.assert_array_equal(a.faces, b.faces.numpy())
        np.testing.assert_allclose(a.verts, b.verts.numpy(), atol=1e-6)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_round_sdf_puts_the_hull_outside_and_leaves_the_rest_to_its_sign(kind):
    hull = GRID.hull_vertices()
    x = np.random.default_rng(2).uniform(-1, 1, (2, GRID.num_verts, 4)).astype(np.float32)
    x[:, hull, 0] = -0.5  # the hull inside: rounding must open nothing there
    rounded = np.asarray(round_sdf(torch.from_numpy(x) if kind == "torch" else x, hull))
    assert (rounded[:, hull, 0] == 1.0).all()
    np.testing.assert_array_equal(rounded[:, ~hull, 0], np.where(x[:, ~hull, 0] >= 0, 1.0, -1.0))
    assert (rounded[:, ~hull, 0] == -1.0).any() and (rounded[:, ~hull, 0] == 1.0).any()


def test_sample_grids_closes_the_hull_before_refinement_holds_the_signs():
    everything_inside = np.zeros((GRID.num_verts, 4), np.float32)
    everything_inside[:, 0] = -1.0
    schedule = NoiseSchedule()

    def predict(x, t):
        return schedule.x0_to_eps(x, t, np.broadcast_to(everything_inside, x.shape))

    hull = GRID.hull_vertices()
    x_T, x_R, _ = seeded_noise([0, 1], GRID.num_verts)
    open_ = sample_grids(predict, sampler(), x_T, refine_noise=x_R)
    closed = sample_grids(predict, sampler(), x_T, refine_noise=x_R, hull=hull)
    assert (open_[..., 0] == -1.0).all()
    assert (closed[:, hull, 0] == 1.0).all() and (closed[:, ~hull, 0] == -1.0).all()


def test_sample_grids_holds_known_entries_through_both_passes():
    """Completion's conditioning: the known offsets come out exactly as given (free_last 0,
    the default), in the first pass and in the refinement that follows it."""
    predict, x0 = ball_predictor(GRID)
    rng = np.random.default_rng(3)
    known = np.broadcast_to(x0, (2, GRID.num_verts, 4)).copy()
    known[..., 1:] = rng.uniform(-0.5, 0.5, known[..., 1:].shape)  # the model says 0 there
    mask = np.zeros((1, GRID.num_verts, 4), bool)
    mask[0, : GRID.num_verts // 3] = True
    x_T, x_R, _ = seeded_noise([4, 5], GRID.num_verts)

    def run(**options):
        return sample_grids(
            predict, sampler(), x_T, refine_noise=x_R, known=known, known_mask=mask,
            generator=np.random.default_rng(0), **options,
        )  # fmt: skip

    held = run()
    where = np.broadcast_to(mask, held.shape)
    np.testing.assert_allclose(held[where], known[where], atol=1e-6)
    free = ~np.broadcast_to(mask, held.shape)
    free[..., 0] = False
    np.testing.assert_allclose(held[free], 0.0, atol=1e-3)  # the model's offsets elsewhere
    loose = run(free_last=3)  # the last steps move the known entries toward the model's
    assert np.abs(loose[where] - known[where]).max() > 1e-2


def test_sample_grids_draws_from_the_generator_it_is_given_in_both_passes():
    from md_plugins.samplers.ddpm import DDPMSampler

    def predict(x, t):  # an inexact model, so the draws show in the result
        return 0.7 * x + 0.1 * np.sin(7 * x + t[:, None, None] / 100)

    x_T, x_R, _ = seeded_noise([6], GRID.num_verts)
    ddpm = DDPMSampler(NoiseSchedule())
    ddpm.set_timesteps(10)
    ticks = []

    def run(seed):
        return sample_grids(
            predict, ddpm, x_T, refine_noise=x_R, generator=np.random.default_rng(seed),
            progress=lambda: ticks.append(1),
        )  # fmt: skip

    first, again, other = run(0), run(0), run(1)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first[..., 0], other[..., 0])  # the first pass's draws
    assert len(ticks) == 3 * 2 * 10  # every step of both passes, three runs


def test_grids_to_meshes_reads_the_sdf_channel_the_offsets_and_the_cleanup_it_is_given():
    _, x0 = ball_predictor(GRID)
    x = x0[None].copy()
    x[0, :, 1:] = np.random.default_rng(4).uniform(-1, 1, (GRID.num_verts, 3))
    rest = x.copy()
    rest[..., 1:] = 0.0

    def radius(x, deform_scale, cleanup=None):
        (mesh,) = grids_to_meshes(
            GRID, x, extract_numpy, deform_scale=deform_scale, cleanup=cleanup
        )
        return mesh, np.linalg.norm(mesh.verts, axis=1).mean()

    still, r_still = radius(x, 0.0)
    at_rest, r_rest = radius(rest, 0.5)
    np.testing.assert_allclose(still.verts, at_rest.verts)  # deform_scale 0: offsets unused
    assert 0.2 < r_rest < 0.4  # the ball of radius 0.3 the SDF channel holds
    moved, _ = radius(x, 0.5)
    assert np.abs(moved.verts - at_rest.verts).max() > 0.01
    laplacian = CleanupConfig(smoother="laplacian", smooth_iterations=10)
    _, r_smoothed = radius(rest, 0.5, laplacian)
    assert r_smoothed < r_rest - 0.005  # the paper's smoother shrinks: it was applied


def test_seeded_noise_gives_float32_for_both_passes():
    first, second, _ = seeded_noise([1], GRID.num_verts)
    assert first.dtype == second.dtype == np.float32
