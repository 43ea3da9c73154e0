"""The noise schedule: tables against their closed forms, conversions on numpy and torch."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError

T = 1000


def linear_alpha_bar(beta_start: float = 1e-4, beta_end: float = 0.02, steps: int = T):
    """abar_t = prod_{s<=t} (1 - beta_s), betas evenly spaced, written out independently."""
    betas = [beta_start + (beta_end - beta_start) * i / (steps - 1) for i in range(steps)]
    return np.array([math.prod(1 - b for b in betas[: t + 1]) for t in range(steps)])


def test_linear_betas_run_from_start_to_end_and_alpha_bar_falls():
    schedule = NoiseSchedule()
    assert schedule.betas.shape == (T,) and schedule.betas.dtype == np.float64
    assert schedule.betas[0] == pytest.approx(1e-4, rel=1e-12)
    assert schedule.betas[-1] == pytest.approx(0.02, rel=1e-12)
    assert np.all(np.diff(schedule.alphas_cumprod) < 0)
    np.testing.assert_allclose(schedule.alphas_cumprod, linear_alpha_bar(), rtol=1e-10)


def test_cosine_alpha_bar_matches_the_closed_form():
    schedule = NoiseSchedule(kind="cosine")

    def f(t):  # Nichol & Dhariwal 2021, eq. 17, s = 0.008
        return math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2

    # label t is the level after t + 1 noising steps; the last beta is capped at 0.999
    closed = np.array([f(t + 1) / f(0) for t in range(T - 1)])
    np.testing.assert_allclose(schedule.alphas_cumprod[:-1], closed, rtol=1e-9)
    assert schedule.betas[-1] == 0.999 and schedule.betas.max() == 0.999


def test_tables_cannot_be_edited_in_place():
    schedule = NoiseSchedule()
    with pytest.raises(ValueError):
        schedule.alphas_cumprod[0] = 0.5


def random_case(seed: int = 0):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-1, 1, (3, 5, 4))
    noise = rng.standard_normal((3, 5, 4))
    t = np.array([0, 417, 999])
    return x0, noise, t


def test_q_sample_and_its_inverses_on_numpy_and_torch():
    schedule = NoiseSchedule()
    x0, noise, t = random_case()
    abar = linear_alpha_bar()[t][:, None, None]
    expected = np.sqrt(abar) * x0 + np.sqrt(1 - abar) * noise

    x_t = schedule.q_sample(x0, t, noise)
    np.testing.assert_allclose(x_t, expected, rtol=1e-12)
    np.testing.assert_allclose(schedule.eps_to_x0(x_t, t, noise), x0, atol=1e-9)
    np.testing.assert_allclose(schedule.x0_to_eps(x_t, t, x0), noise, atol=1e-9)

    tx0, tnoise, tt = torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t)
    tx_t = schedule.q_sample(tx0, tt, tnoise)
    assert isinstance(tx_t, torch.Tensor) and tx_t.dtype == torch.float64
    # same float64 operations in the same order: equal up to the last bit or two
    np.testing.assert_allclose(tx_t.numpy(), x_t, rtol=1e-14, atol=0)
    np.testing.assert_allclose(
        schedule.eps_to_x0(tx_t, tt, tnoise).numpy(),
        schedule.eps_to_x0(x_t, t, noise),
        rtol=1e-14,
        atol=1e-15,
    )
    np.testing.assert_allclose(
        schedule.x0_to_eps(tx_t, tt, tx0).numpy(),
        schedule.x0_to_eps(x_t, t, x0),
        rtol=1e-14,
        atol=1e-15,
    )


def test_score_is_minus_eps_over_the_noise_std():
    schedule = NoiseSchedule()
    _, eps, t = random_case(1)
    abar = linear_alpha_bar()[t][:, None, None]
    score = schedule.eps_to_score(eps, t)
    np.testing.assert_allclose(score, -eps / np.sqrt(1 - abar), rtol=1e-12)
    torch_score = schedule.eps_to_score(torch.from_numpy(eps), torch.from_numpy(t))
    np.testing.assert_allclose(torch_score.numpy(), score, rtol=1e-14)


def test_per_sample_timesteps_broadcast_over_the_batch():
    schedule = NoiseSchedule()
    x0, noise, t = random_case(2)
    batched = schedule.q_sample(x0, t, noise)
    for b, label in enumerate(t.tolist()):
        one = schedule.q_sample(x0[b : b + 1], label, noise[b : b + 1])
        np.testing.assert_array_equal(batched[b : b + 1], one)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_an_int_timestep_keeps_the_input_dtype(kind):
    schedule = NoiseSchedule()
    x = np.ones((2, 3, 4), np.float32)
    if kind == "torch":
        x = torch.from_numpy(x)
    assert schedule.q_sample(x, 10, x).dtype == x.dtype
    labels = np.array([3, 4]) if kind == "numpy" else torch.tensor([3, 4])
    assert schedule.q_sample(x, labels, x).dtype == x.dtype


@pytest.mark.parametrize("t", [T, -1, np.array([0, T]), np.array([0.5, 1.0])])
def test_timesteps_outside_the_labels_are_refused(t):
    schedule = NoiseSchedule()
    x = np.zeros((2, 3, 4))
    with pytest.raises(MdError, match="timestep"):
        schedule.q_sample(x, t, x)


@pytest.mark.parametrize(
    ("fields", "hint"),
    [
        ({"kind": "sigmoid"}, "linear, cosine"),
        ({"num_timesteps": 0}, "at least 1"),
        ({"beta_start": 0.0}, "0 < beta_start"),
        ({"num_timesteps": 10.0}, "integer"),
        ({"beta_start": 0.03}, "beta_start <= beta_end"),
        ({"beta_end": 1.0}, "beta_end < 1"),
        ({"beta_start": "1e-4"}, "numbers"),
    ],
)
def test_bad_fields_say_what_to_fix(fields, hint):
    with pytest.raises(MdError, match=hint):
        NoiseSchedule(**fields)


def test_the_edge_cases_of_the_fields_are_schedules():
    one = NoiseSchedule(num_timesteps=1)
    assert one.alphas_cumprod.tolist() == [1 - 1e-4]
    constant = NoiseSchedule(beta_start=0.01, beta_end=0.01, num_timesteps=3)
    np.testing.assert_allclose(constant.alphas_cumprod, 0.99 ** np.arange(1, 4), rtol=1e-14)


@pytest.mark.parametrize("t", [-2, T])
def test_alpha_bar_takes_the_labels_and_minus_one(t):
    schedule = NoiseSchedule()
    assert schedule.alpha_bar(-1) == 1.0
    assert schedule.alpha_bar(T - 1) == schedule.alphas_cumprod[-1]
    with pytest.raises(MdError, match=rf"timestep {t} is outside \[-1, 1000\)"):
        schedule.alpha_bar(t)


def test_to_dict_round_trips_through_json():
    schedule = NoiseSchedule(kind="cosine", num_timesteps=500)
    restored = NoiseSchedule.from_dict(json.loads(json.dumps(schedule.to_dict())))
    assert restored == schedule
    np.testing.assert_array_equal(restored.alphas_cumprod, schedule.alphas_cumprod)


def test_from_dict_names_unknown_keys():
    with pytest.raises(MdError, match=r"unknown noise schedule key\(s\) betas, steps"):
        NoiseSchedule.from_dict({"kind": "linear", "steps": 10, "betas": []})
    with pytest.raises(MdError, match="must be an object with keys kind, .*; got list"):
        NoiseSchedule.from_dict(["linear"])


# torch-free import ----------------------------------------------------------------------

MODULES = [
    "mdcore.diffusion.arrays",
    "mdcore.diffusion.schedule",
    "mdcore.diffusion.sampler",
    "mdcore.diffusion.loop",
    "md_plugins.samplers.ddpm",
    "md_plugins.samplers.ddim",
    "md_plugins.samplers.euler_maruyama",
]

NUMPY_SAMPLE = """
import importlib
import numpy as np
for name in {modules!r}:
    importlib.import_module(name)
from mdcore.diffusion.loop import generate
from mdcore.diffusion.schedule import NoiseSchedule
from md_plugins.samplers.ddpm import DDPMSampler
rng = np.random.default_rng(0)
sampler = DDPMSampler(NoiseSchedule(num_timesteps=20))
x_T = rng.standard_normal((2, 5, 4)).astype(np.float32)
x = generate(lambda x, t: 0.1 * x, sampler, x_T,
             vertex_mask=np.array([1, 1, 0, 1, 1], bool), generator=rng)
assert x.shape == (2, 5, 4) and x.dtype == np.float32 and np.isfinite(x).all()
assert sys.modules["torch"] is None
print("sampled without torch")
"""


def test_diffusion_imports_and_samples_without_torch():
    blocked = "import sys\nsys.modules['torch'] = None  # every 'import torch' now fails\n"
    result = subprocess.run(
        [sys.executable, "-c", blocked + NUMPY_SAMPLE.format(modules=MODULES)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "sampled without torch" in result.stdout
