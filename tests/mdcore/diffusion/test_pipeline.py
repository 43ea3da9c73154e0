"""The generation pipeline: a sample depends on its seed, sampler and steps alone (not its
batch, nor numpy vs torch), one progress step per denoiser call, conditioning holds its
entries, and every mistake is one FieldError naming the field."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from md_plugins.extractors.marching_tets_extractor import MarchingTets
from md_plugins.grids.bcc import build
from md_plugins.samplers.ddim import DDIMSampler
from md_plugins.samplers.ddpm import DDPMSampler
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.pipeline import Condition, Pipeline
from mdcore.diffusion.sampler import build_sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from mdcore.geometry.cleanup import CLEANUPS
from mdcore.geometry.hull import close_at_hull
from mdcore.geometry.marching_tets_numpy import NumpyMarchingTets

GRID = build(8)
SCHEDULE = NoiseSchedule()


class Wobbly:
    """A made-up denoiser, elementwise in x and t, in numpy or torch: wrong in a
    sign-changing way, so the samples are not trivial, and the same function in both."""

    def __init__(self, kind: str = "numpy") -> None:
        self.kind = kind

    def __call__(self, x, t):
        lib = torch if self.kind == "torch" else np
        return 0.7 * x + 0.1 * lib.sin(7 * x + t[:, None, None] / 100)

    def asarray(self, values):
        return torch.from_numpy(np.ascontiguousarray(values)) if self.kind == "torch" else values

    def numpy(self, values):
        return values.numpy() if self.kind == "torch" else np.asarray(values)


def pipeline(kind: str = "numpy", sampler=DDIMSampler, **config) -> Pipeline:
    extractor = MarchingTets() if kind == "torch" else NumpyMarchingTets()
    return Pipeline(
        Wobbly(kind),
        sampler(SCHEDULE),
        extractor,
        GRID,
        deform_scale=1.0,
        config=SampleConfig(**{"steps": 5, "cleanup": None, **config}),
    )


@pytest.mark.parametrize("sampler", [DDIMSampler, DDPMSampler], ids=["ddim", "ddpm"])
def test_a_sample_depends_on_its_seed_not_its_batch_nor_the_array_library(sampler):
    seeds = [4, 9, 2]
    one_by_one = list(pipeline(sampler=sampler, batch=1).generate(seeds))
    together = list(pipeline(sampler=sampler, batch=3).generate(seeds))
    in_torch = list(pipeline("torch", sampler=sampler, batch=2).generate(seeds))
    assert [s.seed for s in together] == seeds and [s.index for s in together] == [0, 1, 2]
    for a, b, c in zip(one_by_one, together, in_torch, strict=True):
        np.testing.assert_array_equal(a.x, b.x)  # numpy: the same arithmetic, row by row
        np.testing.assert_allclose(c.x, a.x, atol=1e-5)
        assert np.array_equal(a.mesh.faces, c.mesh.faces) and a.mesh.num_faces > 0
        np.testing.assert_allclose(c.mesh.verts, a.mesh.verts, atol=1e-5)
        assert isinstance(c.mesh.verts, np.ndarray) and c.x.dtype == np.float32
    assert not np.array_equal(together[0].x, together[1].x)
    # the same seed at another position of another call
    (again,) = pipeline(sampler=sampler, batch=2).generate([9])
    np.testing.assert_array_equal(again.x, together[1].x)


@pytest.mark.parametrize(("refine", "batch", "count"), [(True, 2, 3), (False, 4, 3), (True, 3, 3)])
def test_the_progress_count_is_one_step_per_denoiser_call(refine, batch, count):
    calls, counted = [], []

    class Counting(Wobbly):
        def __call__(self, x, t):
            calls.append(len(x))
            return super().__call__(x, t)

    p = pipeline(refine=refine, batch=batch)
    p.predictor = Counting()
    list(p.generate(range(count), on_step=lambda: counted.append(1)))
    assert len(counted) == len(calls) == p.total_steps(count)
    assert p.total_steps(count) == -(-count // batch) * 5 * (2 if refine else 1)


def test_states_and_meshes_are_what_generate_gives():
    p = pipeline(batch=2)
    samples = list(p.generate([1, 2, 3]))
    states = p.states([1, 2, 3])
    np.testing.assert_array_equal(states, np.stack([s.x for s in samples]))
    for mesh, s in zip(p.meshes(states), samples, strict=True):
        np.testing.assert_array_equal(mesh.faces, s.mesh.faces)


def test_a_condition_holds_its_entries_exactly_and_the_seeds_change_the_rest():
    rng = np.random.default_rng(0)
    known = np.concatenate(
        [
            # outside at the hull, as a fit leaves it
            close_at_hull(GRID, np.where(rng.random(GRID.num_verts) < 0.4, -1.0, 1.0))[:, None],
            rng.uniform(-0.5, 0.5, (GRID.num_verts, 3)),
        ],
        axis=1,
    ).astype(np.float32)
    mask = rng.random((GRID.num_verts, 1)) < 0.5
    for kind in ("numpy", "torch"):
        samples = list(
            pipeline(kind, batch=2).generate([0, 1, 2], condition=Condition(known, mask))
        )
        held = np.broadcast_to(mask, known.shape)
        for s in samples:
            np.testing.assert_array_equal(s.x[held], known[held])
        assert not np.array_equal(samples[0].x, samples[1].x)


@pytest.mark.parametrize(
    ("condition", "field"),
    [
        (
            Condition(
                np.zeros((GRID.num_verts, 4), np.float32), np.ones((GRID.num_verts, 1), bool), 5
            ),
            "free_last",
        ),
        (Condition(np.zeros((3, 4), np.float32), np.ones((3, 1), bool)), "known"),
    ],
    ids=["free-last-of-every-step", "another-grid"],
)
def test_a_condition_that_cannot_apply_is_refused_at_the_call(condition, field):
    with pytest.raises(FieldError) as caught:
        pipeline().generate([0], condition=condition)  # no iteration: refused at the call
    assert caught.value.field == field


def test_steps_are_checked_once_against_the_schedule_and_batch_by_the_config():
    with pytest.raises(FieldError, match=r"steps=0: must be an integer in \[1, 1000\]"):
        pipeline(steps=0)
    with pytest.raises(FieldError, match=r"steps=1001"):
        pipeline(steps=1001)
    with pytest.raises(FieldError, match=r"batch=0: must be an integer of at least 1"):
        SampleConfig(batch=0)


def test_a_pipeline_built_from_a_sampler_factory_records_its_name_and_options():
    p = Pipeline.create(
        Wobbly(),
        GRID,
        SCHEDULE,
        sampler=("ddim", DDIMSampler),
        extractor=NumpyMarchingTets(),
        deform_scale=1.0,
        config=SampleConfig(options={"eta": 0.5}, steps=3),
        about={"run": "r", "step": 7},
    )
    assert (p.config.sampler, p.sampler.eta, len(p.sampler.timesteps)) == ("ddim", 0.5, 3)
    assert p.about == {"run": "r", "step": 7} and not p.sampler.deterministic
    with pytest.raises(FieldError, match="eta=0.5: does not apply to the ddpm sampler"):
        build_sampler("ddpm", DDPMSampler, SCHEDULE, {"eta": 0.5})


def test_the_sampling_defaults_have_one_source():
    defaults = SampleConfig()
    assert (defaults.sampler, defaults.steps, defaults.refine, defaults.batch) == (
        "auto",
        10,
        False,
        8,
    )
    assert defaults.cleanup == CLEANUPS["none"]  # components only
    assert SampleConfig.from_dict(SampleConfig(options={"eta": 0.2}).to_dict()) == SampleConfig(
        options={"eta": 0.2}
    )


def test_seeds_may_be_any_iterable_taken_a_batch_at_a_time():
    listed = list(pipeline(batch=2).generate([3, 4, 5]))
    streamed = list(pipeline(batch=2).generate(iter(range(3, 6))))
    assert [s.index for s in streamed] == [0, 1, 2] and [s.seed for s in streamed] == [3, 4, 5]
    for a, b in zip(listed, streamed, strict=True):
        np.testing.assert_array_equal(a.x, b.x)


class Broken(Wobbly):
    def __init__(self, how: str) -> None:
        super().__init__()
        self.how = how

    def __call__(self, x, t):
        eps = super().__call__(x, t)
        if self.how == "shape":
            return eps[..., :3]
        eps[1, 5, 2] = np.nan  # the second sample of the batch only
        return eps


def test_a_network_that_returns_the_wrong_shape_or_nan_is_one_line_naming_where():
    p = pipeline(batch=2)
    p.predictor = Broken("shape")
    with pytest.raises(
        MdError, match=r"returned eps \[2, \d+, 3\] for x \[2, \d+, 4\] at step 1 of 5"
    ):
        list(p.generate([0, 1]))
    p.predictor = Broken("nan")
    with pytest.raises(MdError, match=r"returned NaN or inf: the grid states of seed\(s\) 8 hold"):
        list(p.generate([7, 8]))
