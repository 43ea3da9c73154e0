"""Interpolation: the frame noises run along the arc between the seeds' noises, the end frames
are the seeds' plain samples, the frames in between change gradually, and a sampler that adds
noise is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mdcore.diffusion.generation import seeded_noise
from mdcore.diffusion.interpolation import frame_noises, frame_weights, slerp
from mdcore.errors import FieldError, MdError
from tests.runs import run_pipeline

SEEDS = (3, 5)


def run_frames(run, frames: int, **options):
    options = {"steps": 4, "cleanup": None, **options}
    return list(run_pipeline(run, **options).interpolate(SEEDS, frames))


def plain_sample(run, seed: int):
    (s,) = run_pipeline(run, steps=4, cleanup=None).generate([seed])
    return s


def test_frame_noises_run_along_the_arc_between_the_seeds_noises():
    weights = frame_weights(SEEDS, 5)
    x_T, x_R = frame_noises(SEEDS, weights, 300)
    (a_T, b_T), (a_R, b_R), _ = seeded_noise(SEEDS, 300)
    assert weights.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert np.array_equal(x_T[0], a_T) and np.array_equal(x_T[-1], b_T)
    assert np.array_equal(x_R[0], a_R) and np.array_equal(x_R[-1], b_R)
    # the arc keeps the noise's norm (a straight line would dip by ~sqrt(2) halfway)
    norms = np.linalg.norm(x_T.reshape(5, -1), axis=1)
    np.testing.assert_allclose(norms, norms[0], rtol=0.05)
    # a part of the weights gives those frames alone (a pipeline's batch of frames)
    part_T, _ = frame_noises(SEEDS, weights[2:4], 300)
    np.testing.assert_array_equal(part_T, x_T[2:4])


@pytest.mark.parametrize(
    ("seeds", "frames", "field"),
    [
        ((3, 3), 4, "seeds"),
        ((1, 2, 3), 4, "seeds"),
        (SEEDS, 1, "frames"),
        (SEEDS, 2.5, "frames"),
        (SEEDS, True, "frames"),
    ],
)
def test_bad_seeds_or_frames_name_the_field(seeds, frames, field):
    with pytest.raises(FieldError) as caught:
        frame_weights(seeds, frames)
    assert caught.value.field == field
    assert caught.value.value == (frames if field == "frames" else list(seeds))
    assert caught.value.problem.startswith("must be an integer" if field == "frames" else "give")


def test_two_frames_are_the_two_ends():
    assert frame_weights(SEEDS, 2).tolist() == [0.0, 1.0]


def test_slerp_follows_the_arc_between_its_ends():
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([0.0, 2.0, 0.0])
    np.testing.assert_allclose(slerp(a, b, 0.0), a, atol=1e-15)
    np.testing.assert_allclose(slerp(a, b, 1.0), b, atol=1e-15)
    # a quarter circle between perpendicular ends: at w = 1/2, sin(pi/4) / sin(pi/2) of each
    np.testing.assert_allclose(slerp(a, b, 0.5), np.sqrt(0.5) * (a + b), atol=1e-15)
    half = slerp(torch.from_numpy(a), torch.from_numpy(b), 0.5)
    np.testing.assert_allclose(half.numpy(), np.sqrt(0.5) * (a + b), atol=1e-15)
    np.testing.assert_allclose(slerp(a, 3 * a, 0.5), 2 * a)


@pytest.mark.parametrize("degrees", [45, 135, 179])
def test_slerp_halfway_between_ends_at_an_angle(degrees):
    theta = math.radians(degrees)
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([math.cos(theta), math.sin(theta), 0.0])
    coefficient = math.sin(theta / 2) / math.sin(theta)
    np.testing.assert_allclose(slerp(a, b, 0.5), coefficient * (a + b), atol=1e-14)
    np.testing.assert_allclose(slerp(2 * a, b, 0.5), coefficient * (2 * a + b), atol=1e-14)


def test_slerp_of_nearly_parallel_and_of_opposite_arrays():
    # seed 5: the cosine of a and 3a rounds to 1 + 2e-16, outside acos's domain
    a = np.random.default_rng(5).standard_normal(7)
    b = 3 * a
    assert float((a * b).sum()) / math.sqrt(float((a * a).sum()) * float((b * b).sum())) > 1
    np.testing.assert_allclose(slerp(a, b, 0.25), 1.5 * a, rtol=1e-12)
    with pytest.raises(MdError, match="opposite arrays"):
        slerp(a, -3 * a, 0.5)


def test_slerp_ends_are_its_inputs_bit_for_bit():
    # interpolation frames at w = 0 and 1 must be the plain samples of their seeds
    a, b = np.random.default_rng(8).standard_normal((2, 300, 4)).astype(np.float32)
    assert np.array_equal(slerp(a, b, 0.0), a) and np.array_equal(slerp(a, b, 1.0), b)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    assert torch.equal(slerp(ta, tb, 0.0), ta) and torch.equal(slerp(ta, tb, 1.0), tb)


def test_the_end_frames_are_the_plain_samples_of_the_two_seeds(tiny_unet_run):
    for batch in (1, 3):
        frames = run_frames(tiny_unet_run, 3, batch=batch)
        assert [f.weight for f in frames] == [0.0, 0.5, 1.0]
        assert [f.seed for f in frames] == [SEEDS[0], SEEDS[1], SEEDS[1]]
        np.testing.assert_allclose(frames[0].x, plain_sample(tiny_unet_run, SEEDS[0]).x, atol=1e-6)
        np.testing.assert_allclose(frames[-1].x, plain_sample(tiny_unet_run, SEEDS[1]).x, atol=1e-6)
        assert not np.array_equal(frames[1].x, frames[0].x)


def test_neighbouring_frames_differ_less_than_the_ends(tiny_unet_run):
    frames = run_frames(tiny_unet_run, 6, refine=False)
    x = np.stack([f.x for f in frames])
    ends = float(np.abs(x[-1] - x[0]).mean())
    steps = np.abs(x[1:] - x[:-1]).reshape(5, -1).mean(1)
    assert ends > 0 and float(steps.max()) < ends


@pytest.mark.parametrize(
    "config", [{"sampler": "ddpm"}, {"sampler": "ddim", "options": {"eta": 0.5}}], ids=str
)
def test_a_sampler_that_adds_noise_is_refused_before_any_work(tiny_unet_run, config):
    pipeline = run_pipeline(tiny_unet_run, steps=2, **config)
    with pytest.raises(FieldError, match="interpolation needs a deterministic sampler") as caught:
        pipeline.interpolate(SEEDS, 2)
    assert caught.value.field == "sampler"
