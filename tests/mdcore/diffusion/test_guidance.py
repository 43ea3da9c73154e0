"""Families and classifier-free guidance: the mixing arithmetic, the labels the network is
called with, and a two-family toy that the label separates."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mdcore
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.guidance import calls_per_step, family_fields, family_label, guided
from mdcore.diffusion.pipeline import Pipeline
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.diffusion.torch_pipeline import TorchPredictor
from mdcore.errors import FieldError
from mdcore.train.config import TrainConfig
from mdcore.train.step import Trainer
from tests.runs import run_pipeline


class Recorder:
    """A predictor whose eps is x times (1 + label) (x where no label is given), recording the
    labels and batch of every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, x, t, *label):
        self.calls.append((len(x), None if not label else label[0].tolist()))
        if not label:
            return x.copy()
        return x * (1.0 + label[0].astype(x.dtype)[:, None, None])


@pytest.fixture
def x():
    return np.random.default_rng(0).standard_normal((3, 5, 4)).astype(np.float32)


def test_scale_one_is_the_family_and_zero_the_null_label_in_one_call(x):
    t = np.full(3, 7)
    for scale, label, factor in ((1.0, 1, 2.0), (0.0, 1, 4.0)):  # null label = num_classes = 3
        predict = Recorder()
        np.testing.assert_allclose(guided(predict, label, 3, scale)(x, t), x * factor)
        assert predict.calls == [(3, [label if scale == 1 else 3] * 3)]


def test_other_scales_mix_both_terms_from_one_call_on_twice_the_batch(x):
    predict = Recorder()
    eps = guided(predict, 0, 2, 2.5)(x, np.full(3, 7))
    family, unconditional = x * 1.0, x * 3.0  # labels 0 and the null label 2
    np.testing.assert_allclose(eps, unconditional + 2.5 * (family - unconditional), rtol=1e-6)
    assert predict.calls == [(6, [0, 0, 0, 2, 2, 2])]
    assert calls_per_step(0, 2.5) == 2 and calls_per_step(0, 1.0) == calls_per_step(None, 3) == 1


def test_no_family_calls_the_predictor_without_a_label(x):
    predict = Recorder()
    np.testing.assert_array_equal(guided(predict, None, 2, 4.0)(x, np.full(3, 1)), x)
    assert predict.calls == [(3, None)]


def test_family_label_names_what_the_model_has():
    assert family_label(("ball", "blob"), "blob") == 1
    assert family_label(("ball", "blob"), None) is None
    for families, problem in ((("ball", "blob"), "families are ball, blob"), ((), "without")):
        with pytest.raises(FieldError, match=problem) as caught:
            family_label(families, "chair")
        assert (caught.value.field, caught.value.value) == ("family", "chair")


def test_what_a_sample_records_and_calls_of_its_family():
    assert family_fields(None, 1.0) == {}
    assert family_fields("blob", 2.5) == {"family": "blob", "guidance": 2.5}
    # w = 0 is the null label alone and w = 1 the family alone: one call a step
    assert [calls_per_step(0, w) for w in (0, 1, 2.5)] == [1, 1, 2]
    assert calls_per_step(None, 2.5) == 1


def test_guidance_zero_is_the_unconditional_model(tiny_family_run):
    unconditional = run_pipeline(tiny_family_run, steps=4, batch=2).states(range(2))
    zero = run_pipeline(tiny_family_run, steps=4, batch=2, guidance=0.0)
    np.testing.assert_array_equal(zero.states(range(2), family="ball"), unconditional)
    ball = run_pipeline(tiny_family_run, steps=4, batch=2).states(range(2), family="ball")
    assert np.abs(ball - unconditional).max() > 1e-4  # the label reaches the samples


def test_guided_states_do_not_depend_on_the_batch(tiny_family_run):
    one = run_pipeline(tiny_family_run, steps=4, batch=1, guidance=3.0)
    three = run_pipeline(tiny_family_run, steps=4, batch=3, guidance=3.0)
    np.testing.assert_allclose(
        one.states(range(3), family="blob"), three.states(range(3), family="blob"), atol=2e-6
    )


def test_a_model_without_families_refuses_one(tiny_unet_run):
    pipeline = run_pipeline(tiny_unet_run, steps=2)
    with pytest.raises(FieldError, match="trained without families"):
        pipeline.generate(range(1), family="chair")


def test_two_families_are_separated_by_the_label():
    """Family "plus" holds every channel at +0.5, "minus" at -0.5: after training with
    label dropout, the same seeds land on the side of the family asked for."""
    grid = mdcore.get("grid", "bcc")(resolution=8)
    factory = mdcore.get("denoiser", "gnn")
    torch.manual_seed(0)
    model = factory(grid, factory.config_class.preset("tiny", num_classes=2))
    config = TrainConfig(batch=8, lr=3e-3, warmup=0, label_dropout=0.2)
    trainer = Trainer(model, NoiseSchedule(), config, torch.device("cpu"))
    labels = torch.arange(8) % 2
    x0 = (0.5 - labels.float())[:, None, None].expand(8, grid.num_verts, 4).contiguous()
    for step in range(300):
        trainer.step(x0, step, labels)
    model.eval()
    pipeline = Pipeline.create(
        TorchPredictor(model),
        grid,
        NoiseSchedule(),
        sampler=("ddim", mdcore.get("sampler", "ddim")),
        extractor=None,
        deform_scale=1.0,
        config=SampleConfig(sampler="ddim", steps=20, cleanup=None),
        families=("plus", "minus"),
    )
    offsets = {
        family: pipeline.states(range(8), family=family)[..., 1:].mean(axis=(1, 2))
        for family in ("plus", "minus")
    }
    assert (offsets["plus"] > 0.15).all(), offsets["plus"]
    assert (offsets["minus"] < -0.15).all(), offsets["minus"]


def test_guidance_without_a_family_is_refused(tiny_family_run):
    pipeline = run_pipeline(tiny_family_run, steps=2, guidance=2.0)
    with pytest.raises(FieldError, match="guides the samples of a family"):
        pipeline.states(range(1))
    assert pipeline.states(range(1), family="ball").shape[0] == 1
