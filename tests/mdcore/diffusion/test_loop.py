"""The generation loop: replacement conditioning, padding, and numpy/torch parity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from md_plugins.samplers.ddim import DDIMSampler
from md_plugins.samplers.ddpm import DDPMSampler
from mdcore.diffusion.loop import generate
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError

T = 100
SCHEDULE = NoiseSchedule(num_timesteps=T)
ABAR = np.cumprod(1 - np.linspace(1e-4, 0.02, T))
B, V, C = 2, 7, 4


class RecordingRng:
    """A numpy Generator stand-in that keeps every standard-normal draw."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.draws: list[np.ndarray] = []

    def standard_normal(self, size):
        draw = self.rng.standard_normal(size)
        self.draws.append(draw)
        return draw


class RecordingModel:
    """eps = a fixed function of (x, t); keeps each input x and the draws made before it."""

    def __init__(self, rng: RecordingRng | None = None) -> None:
        self.rng = rng
        self.inputs: list[tuple] = []  # (x, number of draws made before this call)
        self.labels: list = []

    def __call__(self, x, t):
        self.labels.append(t)
        copy = x.clone() if isinstance(x, torch.Tensor) else x.copy()
        self.inputs.append((copy, 0 if self.rng is None else len(self.rng.draws)))
        return 0.3 * x + 0.001 * float(t[0])


def samplers(n: int):
    ddim, ddpm = DDIMSampler(SCHEDULE, eta=0.0), DDPMSampler(SCHEDULE)
    ddim.set_timesteps(n)
    ddpm.set_timesteps(n)
    return {"ddim": ddim, "ddpm": ddpm}


@pytest.mark.parametrize("name", ["ddim", "ddpm"])
def test_known_entries_sit_at_the_noise_level_of_each_step(name):
    sampler = samplers(10)[name]
    data = np.random.default_rng(1)
    x_T, known = data.standard_normal((B, V, C)), data.uniform(-1, 1, (B, V, C))
    known_mask = data.random((1, V, C)) < 0.5
    where_known = np.broadcast_to(known_mask, (B, V, C))
    rng = RecordingRng(2)
    model = RecordingModel(rng)

    x_0 = generate(model, sampler, x_T, known=known, known_mask=known_mask, generator=rng)

    labels = sampler.timesteps.tolist()
    assert len(model.inputs) == len(labels)
    for i, (t, (x, drawn)) in enumerate(zip(labels, model.inputs, strict=True)):
        # the first input noises known with x_T itself; later ones with the step's last draw
        z = x_T if i == 0 else rng.draws[drawn - 1]
        level = np.sqrt(ABAR[t]) * known + np.sqrt(1 - ABAR[t]) * z
        np.testing.assert_allclose(x[where_known], level[where_known], rtol=1e-12, atol=1e-12)
        assert not np.allclose(x[~where_known], level[~where_known])
    np.testing.assert_array_equal(x_0[where_known], known[where_known])
    assert not np.allclose(x_0[~where_known], known[~where_known])


@pytest.mark.parametrize("name", ["ddim", "ddpm"])
def test_free_last_stops_the_replacement_for_exactly_the_last_steps(name):
    data = np.random.default_rng(6)
    x_T, known = data.standard_normal((B, V, C)), data.uniform(-1, 1, (B, V, C))
    known_mask = data.random((1, V, C)) < 0.5
    where_known = np.broadcast_to(known_mask, (B, V, C))
    runs = {}
    for free in (0, 3):
        model = RecordingModel()
        x_0 = generate(
            model,
            samplers(8)[name],
            x_T,
            known=known,
            known_mask=known_mask,
            free_last=free,
            generator=np.random.default_rng(7),
        )
        runs[free] = (model.inputs, x_0)
    (held, held_x0), (freed, freed_x0) = runs[0], runs[3]
    # the input of step 5 (of 8) is the last one replacement made; the three after are free
    for i in range(6):
        np.testing.assert_array_equal(held[i][0], freed[i][0])
    for i in (6, 7):
        assert not np.allclose(held[i][0][where_known], freed[i][0][where_known])
    np.testing.assert_array_equal(held_x0[where_known], known[where_known])
    assert not np.allclose(freed_x0[where_known], known[where_known])


def test_free_last_must_leave_a_step_that_holds_the_known_entries():
    def run(free_last: int):
        return generate(
            RecordingModel(),
            samplers(5)["ddim"],
            np.ones((B, V, C)),
            known=np.zeros((B, V, C)),
            known_mask=np.ones((1, V, 1), bool),
            free_last=free_last,
        )

    assert run(4).shape == (B, V, C)  # the first step still replaces
    for free_last in (5, 6, -1, True, 2.0):  # every step free would hold nothing; not counts
        with pytest.raises(FieldError, match=r"must be 0 to 4: fewer than the 5 steps") as caught:
            run(free_last)
        assert (caught.value.field, caught.value.value) == ("free_last", free_last)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_masks_and_known_values_of_other_dtypes_are_taken_as_bool_and_x_dtype(kind):
    data = np.random.default_rng(11)
    x_T, known = data.standard_normal((B, V, C)), data.uniform(-1, 1, (B, V, C))
    known_mask = data.random((1, V, C)) < 0.5
    vertex_mask = np.array([1, 1, 0, 1, 1, 1, 0], bool)
    as_kind = torch.from_numpy if kind == "torch" else np.asarray

    def run(vertex, known_values, mask):
        return generate(
            lambda x, t: 0.3 * x + 0.01 * x.sum(),  # every entry sees every other
            samplers(6)["ddpm"],
            as_kind(x_T),
            vertex_mask=vertex,
            known=known_values,
            known_mask=mask,
            generator=torch.Generator().manual_seed(3)
            if kind == "torch"
            else np.random.default_rng(3),
        )

    expected = run(as_kind(vertex_mask), as_kind(known), as_kind(known_mask))
    # 0/1 integer masks, and known values as float32 (rounded) for float64 x
    rounded = known.astype(np.float32)
    got = run(vertex_mask.astype(np.int64), rounded, known_mask.astype(np.float32))
    assert got.dtype == expected.dtype
    exact = run(as_kind(vertex_mask), rounded.astype(np.float64), as_kind(known_mask))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(exact))
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-6)


def test_vertex_mask_keeps_padding_at_zero():
    sampler = samplers(10)["ddpm"]
    vertex_mask = np.array([1, 0, 1, 1, 0, 1, 1], bool)
    model = RecordingModel()
    x_T = np.random.default_rng(3).standard_normal((B, V, C))

    x_0 = generate(model, sampler, x_T, vertex_mask=vertex_mask, generator=np.random.default_rng(4))

    for x in [*(x for x, _ in model.inputs), x_0]:
        assert np.all(x[:, ~vertex_mask] == 0)
        assert np.all(x[:, vertex_mask] != 0)


def test_numpy_and_torch_loops_agree():
    sampler = samplers(20)["ddim"]
    vertex_mask = np.array([1, 1, 0, 1, 1, 1, 0], bool)
    x_T = np.random.default_rng(5).standard_normal((B, V, C))
    numpy_model, torch_model = RecordingModel(), RecordingModel()

    expected = generate(numpy_model, sampler, x_T, vertex_mask=vertex_mask)
    got = generate(
        torch_model, sampler, torch.from_numpy(x_T), vertex_mask=torch.from_numpy(vertex_mask)
    )

    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-14)
    for t, numpy_t, torch_t in zip(
        sampler.timesteps, numpy_model.labels, torch_model.labels, strict=True
    ):
        assert numpy_t.dtype == np.int64 and numpy_t.tolist() == [t] * B
        assert torch_t.dtype == torch.long and torch_t.tolist() == [t] * B


def test_progress_is_called_once_a_step():
    calls = []
    generate(
        RecordingModel(), samplers(12)["ddim"], np.ones((B, V, C)), progress=lambda: calls.append(1)
    )
    assert len(calls) == 12


@pytest.mark.parametrize(
    ("options", "hint"),
    [
        ({"known": np.zeros((B, V, C))}, "pass both or neither"),
        ({"known_mask": np.ones((1, V, 1), bool)}, "pass both or neither"),
        ({"vertex_mask": np.ones(V + 1, bool)}, r"has 8 entries but x_T \[B, V, C\] has V = 7"),
    ],
)
def test_bad_conditioning_says_what_to_fix(options, hint):
    with pytest.raises(MdError, match=hint):
        generate(RecordingModel(), samplers(5)["ddim"], np.ones((B, V, C)), **options)


def test_a_network_of_the_wrong_shape_is_named_with_the_step():
    def wrong(x, t):
        return x[:, :-1] if int(t[0]) < 50 else x  # wrong from the step below t = 50

    with pytest.raises(MdError) as caught:
        generate(wrong, samplers(5)["ddim"], np.ones((B, V, C)))
    assert str(caught.value) == (
        f"the network returned eps [{B}, {V - 1}, {C}] for x [{B}, {V}, {C}] at step 3 of 5: "
        "it is no denoiser of this grid's [B, V, C]"
    )
