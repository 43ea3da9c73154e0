"""The built-in samplers: the shared contract, each step against its paper's equation,
and sampling a 1-D Gaussian with its exact epsilon."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import md_plugins.samplers.ddim as ddim_module
import md_plugins.samplers.ddpm as ddpm_module
import md_plugins.samplers.dpm_solver as dpm_module
import md_plugins.samplers.euler_maruyama as em_module
from md_plugins.samplers.ddim import DDIMSampler
from md_plugins.samplers.ddpm import DDPMSampler
from md_plugins.samplers.dpm_solver import DPMSolverPlusPlusSampler
from md_plugins.samplers.euler_maruyama import EulerMaruyamaSampler
from mdcore.diffusion.sampler import Sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.registry import Registry

T = 1000
SCHEDULE = NoiseSchedule()

# name -> (constructor, whether a step draws noise)
SAMPLERS = {
    "ddpm": (DDPMSampler, True),
    "ddim-eta0": (lambda s, **kw: DDIMSampler(s, eta=0.0, **kw), False),
    "ddim-eta1": (lambda s, **kw: DDIMSampler(s, eta=1.0, **kw), True),
    "ddim-quadratic": (lambda s, **kw: DDIMSampler(s, spacing="quadratic", **kw), False),
    "ddim-eta1-quadratic": (
        lambda s, **kw: DDIMSampler(s, eta=1.0, spacing="quadratic", **kw),
        True,
    ),
    "euler-maruyama": (EulerMaruyamaSampler, True),
    "dpm-solver-pp": (DPMSolverPlusPlusSampler, False),
    "dpm-solver-pp-quadratic": (
        lambda s, **kw: DPMSolverPlusPlusSampler(s, spacing="quadratic", **kw),
        False,
    ),
}
STOCHASTIC = [name for name, (_, draws) in SAMPLERS.items() if draws]
# A multistep solver extrapolates from its previous step, so it refuses a step at any label
# but the next one of its pass: the tests below that step at scattered labels, or twice at one,
# apply to the one-step samplers only; test_dpm_solver.py checks the same promises over whole
# passes.
MULTISTEP = {"dpm-solver-pp", "dpm-solver-pp-quadratic"}
ONE_STEP = [name for name in SAMPLERS if name not in MULTISTEP]


def make(name: str, n: int | None = None, **options):
    sampler = SAMPLERS[name][0](SCHEDULE, **options)
    if n is not None:
        sampler.set_timesteps(n)
    return sampler


def reference_tables():
    """betas, alphas and abar of the default linear schedule, written out independently."""
    betas = 1e-4 + (0.02 - 1e-4) * np.arange(T) / (T - 1)
    alphas = 1 - betas
    return betas, alphas, np.cumprod(alphas)


def case(seed: int = 0, shape=(2, 6, 4)):
    rng = np.random.default_rng(seed)
    return rng.standard_normal(shape), rng.standard_normal(shape), rng.standard_normal(shape)


# contract --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SAMPLERS)
def test_is_a_sampler_with_all_steps_by_default(name):
    sampler = make(name)
    assert isinstance(sampler, Sampler)
    if "quadratic" not in name:
        np.testing.assert_array_equal(sampler.timesteps, np.arange(T)[::-1])


@pytest.mark.parametrize("name", SAMPLERS)
@pytest.mark.parametrize("n", [1, 7, 50, 333, 999, T])
def test_timesteps_are_n_descending_int64_labels(name, n):
    labels = make(name, n).timesteps
    assert labels.dtype == np.int64 and labels.shape == (n,)
    assert np.all(np.diff(labels) < 0)
    assert labels[-1] >= 0 and labels[0] < T


@pytest.mark.parametrize("name", SAMPLERS)
@pytest.mark.parametrize("n", [0, T + 1, 2.5, True])
def test_set_timesteps_refuses_impossible_counts(name, n):
    with pytest.raises(MdError, match=r"\[1, 1000\]") as caught:
        make(name).set_timesteps(n)
    assert (caught.value.field, caught.value.value) == ("steps", n)


@pytest.mark.parametrize("name", SAMPLERS)
def test_a_timestep_off_the_grid_is_refused(name):
    x, eps, _ = case()
    with pytest.raises(MdError, match="set_timesteps"):
        make(name, 10).step(eps, 5, x)  # 10 steps: labels 900, 800, ..., 0


@pytest.mark.parametrize("name", ONE_STEP)
def test_numpy_and_torch_give_the_same_step(name):
    sampler = make(name, 20)
    x, eps, noise = case(1)
    for t in sampler.timesteps[[0, 10, -1]].tolist():
        expected = sampler.step(eps, t, x, noise=noise)
        got = sampler.step(
            torch.from_numpy(eps), t, torch.from_numpy(x), noise=torch.from_numpy(noise)
        )
        assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-13, atol=1e-14)
        single = sampler.step(
            torch.from_numpy(eps).float(),
            t,
            torch.from_numpy(x).float(),
            noise=torch.from_numpy(noise).float(),
        )
        assert single.dtype == torch.float32


@pytest.mark.parametrize("name", ONE_STEP)
def test_without_noise_the_step_draws_from_the_generator(name):
    sampler = make(name, 20)
    x, eps, _ = case(2)
    t = int(sampler.timesteps[3])
    drawn = sampler.step(eps, t, x, generator=np.random.default_rng(7))
    given = sampler.step(eps, t, x, noise=np.random.default_rng(7).standard_normal(x.shape))
    np.testing.assert_array_equal(drawn, given)
    other_seed = sampler.step(eps, t, x, generator=np.random.default_rng(8))
    # a stochastic step changes with the seed; a deterministic one ignores the generator
    assert np.array_equal(drawn, other_seed) == (not SAMPLERS[name][1])

    tx, teps = torch.from_numpy(x), torch.from_numpy(eps)
    tdrawn = sampler.step(teps, t, tx, generator=torch.Generator().manual_seed(7))
    tnoise = torch.randn(x.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    torch.testing.assert_close(tdrawn, sampler.step(teps, t, tx, noise=tnoise), rtol=0, atol=0)


@pytest.mark.parametrize("name", ONE_STEP)
def test_the_last_step_adds_no_noise(name):
    sampler = make(name, 20)
    x, eps, noise = case(3)
    last = int(sampler.timesteps[-1])
    np.testing.assert_array_equal(
        sampler.step(eps, last, x, noise=noise), sampler.step(eps, last, x, noise=-noise)
    )


@pytest.mark.parametrize("name", ONE_STEP)
def test_every_sampler_clips_the_predicted_x0_unless_told_not_to(name):
    default, unclipped = make(name, 50), make(name, 50, clip_x0=False)
    t = int(default.timesteps[30])
    x, eps, z = case(10)
    eps = 4 * eps  # far from the data: the predicted x0 leaves [-1, 1]
    x0 = SCHEDULE.eps_to_x0(x, t, eps)
    assert np.abs(x0).max() > 1
    implied = SCHEDULE.x0_to_eps(x, t, np.clip(x0, -1, 1))
    clipped = default.step(eps, t, x, noise=z)
    np.testing.assert_allclose(clipped, unclipped.step(implied, t, x, noise=z), rtol=1e-9)
    assert np.abs(clipped - unclipped.step(eps, t, x, noise=z)).max() > 1e-3


@pytest.mark.parametrize("name", SAMPLERS)
def test_the_timesteps_cannot_be_edited_in_place(name):
    labels = make(name, 10).timesteps
    with pytest.raises(ValueError, match="read-only"):
        labels[0] = 5


@pytest.mark.parametrize("name", STOCHASTIC)
def test_noise_of_the_wrong_shape_is_refused(name):
    x, eps, noise = case(4)
    with pytest.raises(MdError, match="must match x"):
        make(name).step(eps, 500, x, noise=noise[:1])


@pytest.mark.parametrize("name", STOCHASTIC)
def test_a_torch_generator_for_numpy_arrays_is_refused(name):
    x, eps, _ = case(4)
    with pytest.raises(MdError, match="numpy.random.Generator"):
        make(name).step(eps, 500, x, generator=torch.Generator())


@pytest.mark.parametrize(
    ("name", "module", "cls"),
    [
        ("ddpm", ddpm_module, DDPMSampler),
        ("ddim", ddim_module, DDIMSampler),
        ("euler-maruyama", em_module, EulerMaruyamaSampler),
        ("dpm-solver-pp", dpm_module, DPMSolverPlusPlusSampler),
    ],
)
def test_the_registry_serves_each_sampler(name, module, cls):
    registry = Registry(plugins=[(name, module)], builtins=False, entry_points=False)
    factory = registry.get("sampler", name)
    assert factory is cls and registry.entry("sampler", name).description
    assert isinstance(factory(SCHEDULE), Sampler)


# each step against its paper -------------------------------------------------------------


@pytest.mark.parametrize("t", [999, 500, 1, 0])
def test_ddpm_step_is_ho_eq_11_with_beta_tilde(t):
    betas, alphas, abar = reference_tables()
    x, eps, z = case(5)
    abar_prev = abar[t - 1] if t > 0 else 1.0
    beta_tilde = (1 - abar_prev) / (1 - abar[t]) * betas[t]
    expected = (x - betas[t] / np.sqrt(1 - abar[t]) * eps) / np.sqrt(alphas[t])
    expected = expected + np.sqrt(beta_tilde) * z
    got = DDPMSampler(SCHEDULE, clip_x0=False).step(eps, t, x, noise=z)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


def test_ddpm_clips_the_predicted_x0_into_the_posterior_mean():
    _, _, abar = reference_tables()
    t = 300
    x, eps, z = case(6)
    eps = 4 * eps  # far from the data: the predicted x0 leaves [-1, 1]
    x0 = (x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
    assert np.abs(x0).max() > 1
    x0 = np.clip(x0, -1, 1)
    alpha, a_prev = abar[t] / abar[t - 1], abar[t - 1]
    mean = (np.sqrt(a_prev) * (1 - alpha) * x0 + np.sqrt(alpha) * (1 - a_prev) * x) / (1 - abar[t])
    sigma = np.sqrt((1 - a_prev) / (1 - abar[t]) * (1 - alpha))
    got = DDPMSampler(SCHEDULE).step(eps, t, x, noise=z)
    np.testing.assert_allclose(got, mean + sigma * z, rtol=1e-10, atol=1e-12)


def test_ddim_leading_spacing():
    np.testing.assert_array_equal(make("ddim-eta0", 50).timesteps, np.arange(0, T, 20)[::-1])
    np.testing.assert_array_equal(make("ddim-eta0", 3).timesteps, [666, 333, 0])


def test_ddim_quadratic_spacing_is_meshdiffusions():
    original = [int(s) for s in np.linspace(0, np.sqrt(T * 0.8), 10) ** 2]
    assert len(set(original)) == 10  # no repeats to lift at this count
    np.testing.assert_array_equal(make("ddim-quadratic", 10).timesteps, original[::-1])
    many = make("ddim-quadratic", 200).timesteps
    assert len(set(many.tolist())) == 200 and many[0] == int(0.8 * T) and many[-1] == 0


@pytest.mark.parametrize("eta", [0.0, 1.0])
@pytest.mark.parametrize("t", [980, 500, 20, 0])
def test_ddim_step_is_song_eq_12(eta, t):
    _, _, abar = reference_tables()
    x, eps, z = case(7)
    a_t = abar[t]
    a_prev = abar[t - 20] if t > 0 else 1.0  # 50 leading steps are 20 labels apart
    sigma = eta * np.sqrt((1 - a_prev) / (1 - a_t)) * np.sqrt(1 - a_t / a_prev)
    x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    expected = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev - sigma**2) * eps + sigma * z
    got = make(f"ddim-eta{eta:.0f}", 50, clip_x0=False).step(eps, t, x, noise=z)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


def test_ddim_eta0_is_deterministic_and_leaves_the_global_rng_alone():
    sampler = make("ddim-eta0", 50)
    x, eps, _ = case(8)
    np.random.seed(0)
    state = np.random.get_state()[1].copy()
    first, second = sampler.step(eps, 500, x), sampler.step(eps, 500, x)
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(np.random.get_state()[1], state)


def test_ddim_eta1_with_all_steps_is_ddpm():
    x, eps, z = case(9)
    ddim = make("ddim-eta1", clip_x0=False)
    ddpm = make("ddpm", clip_x0=False)
    for t in [999, 400, 3]:
        np.testing.assert_allclose(
            ddim.step(eps, t, x, noise=z), ddpm.step(eps, t, x, noise=z), rtol=1e-9, atol=1e-12
        )


@pytest.mark.parametrize(
    ("options", "hint"), [({"eta": 1.5}, "eta"), ({"spacing": "x"}, "spacing")]
)
def test_ddim_refuses_bad_options(options, hint):
    with pytest.raises(MdError, match=hint):
        DDIMSampler(SCHEDULE, **options)


@pytest.mark.parametrize("t", [999, 500, 1])
def test_euler_maruyama_step_is_the_reverse_vp_sde_update(t):
    betas, _, abar = reference_tables()
    x, eps, z = case(10)
    score = -eps / np.sqrt(1 - abar[t])
    expected = x + (0.5 * betas[t] * x + betas[t] * score) + np.sqrt(betas[t]) * z
    got = EulerMaruyamaSampler(SCHEDULE, clip_x0=False).step(eps, t, x, noise=z)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


# sampling a Gaussian with its exact epsilon ----------------------------------------------

MU, S = 0.3, 0.5


ABAR = reference_tables()[2]


def exact_eps(x, t):
    """E[eps | x_t] when x_0 ~ N(MU, S^2): x_t and eps are jointly Gaussian."""
    a = ABAR[t]
    return np.sqrt(1 - a) * (x - np.sqrt(a) * MU) / (a * S**2 + 1 - a)


# DDIM's coarse steps lose variance: each replaces x_0 by E[x_0 | x_t], and the loss grows with
# the step and as S shrinks (100 leading steps: -7% std at eta 0 and -13% at eta 1 for S = 0.2,
# -3% and -7% for S = 0.5). S = 0.5, and the quadratic spacing that puts steps where the data's
# shape forms, keep this test about the arithmetic rather than the discretisation error.
@pytest.mark.parametrize(
    ("name", "n"),
    [
        ("ddpm", T),
        ("ddim-eta0", 100),
        ("ddim-quadratic", 50),
        ("ddim-quadratic", 100),
        ("ddim-eta1-quadratic", 100),
        ("euler-maruyama", T),
    ],
)
def test_sampling_a_gaussian_recovers_its_mean_and_std(name, n):
    sampler = make(name, n, clip_x0=False)
    rng = np.random.default_rng(0)
    x = rng.standard_normal(20_000)
    for t in sampler.timesteps.tolist():
        x = sampler.step(exact_eps(x, t), t, x, generator=rng)
    # the standard error of the mean is S / sqrt(20000) = 0.0035, a quarter of 5% of MU
    assert abs(x.mean() - MU) <= 0.05 * MU
    assert abs(x.std() - S) <= 0.05 * S
