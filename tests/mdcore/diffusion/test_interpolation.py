"""Interpolation: the end frames are the seeds' plain samples, the frames in between change
gradually, and the sampler is DDIM with eta 0 whatever the config names."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdcore.diffusion.generation import seeded_noise
from mdcore.diffusion.interpolation import frame_noises, interpolate
from mdcore.diffusion.sampling import SampleConfig
from mdcore.errors import MdError
from tests.runs import on_run, sample_run

SEEDS = (3, 5)


def run_frames(run, frames: int, **options):
    return on_run(run, interpolate, SEEDS, frames, SampleConfig(steps=4, cleanup=None, **options))


def plain_sample(run, seed: int):
    (s,) = sample_run(run, 1, SampleConfig(steps=4, cleanup=None, seed=seed))
    return s


def test_frame_noises_run_along_the_arc_between_the_seeds_noises():
    weights, x_T, x_R = frame_noises(SEEDS, 5, 300)
    (a_T, b_T), (a_R, b_R), _ = seeded_noise(SEEDS, 300)
    assert weights.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert np.array_equal(x_T[0], a_T) and np.array_equal(x_T[-1], b_T)
    assert np.array_equal(x_R[0], a_R) and np.array_equal(x_R[-1], b_R)
    # the arc keeps the noise's norm (a straight line would dip by ~sqrt(2) halfway)
    norms = np.linalg.norm(x_T.reshape(5, -1), axis=1)
    np.testing.assert_allclose(norms, norms[0], rtol=0.05)
    with pytest.raises(MdError, match="two seeds and at least 2 frames"):
        frame_noises(SEEDS, 1, 300)


def test_the_end_frames_are_the_plain_samples_of_the_two_seeds(tiny_unet_run):
    frames = run_frames(tiny_unet_run, 3)
    assert [f.weight for f in frames] == [0.0, 0.5, 1.0]
    assert torch.equal(frames[0].x, plain_sample(tiny_unet_run, SEEDS[0]).x)
    assert torch.equal(frames[-1].x, plain_sample(tiny_unet_run, SEEDS[1]).x)
    assert not torch.equal(frames[1].x, frames[0].x)


def test_neighbouring_frames_differ_less_than_the_ends(tiny_unet_run):
    frames = run_frames(tiny_unet_run, 6, refine=False)
    x = torch.stack([f.x for f in frames])
    ends = float((x[-1] - x[0]).abs().mean())
    steps = (x[1:] - x[:-1]).abs().flatten(1).mean(1)
    assert ends > 0 and float(steps.max()) < ends


def test_the_sampler_is_ddim_without_noise_whatever_the_config_says(tiny_unet_run):
    default = run_frames(tiny_unet_run, 2)
    for config in [{"sampler": "ddpm"}, {"sampler": "ddim", "options": (("eta", 1.0),)}]:
        named = run_frames(tiny_unet_run, 2, **config)
        assert all(torch.equal(a.x, b.x) for a, b in zip(named, default, strict=True)), config
