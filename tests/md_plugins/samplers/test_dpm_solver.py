"""DPM-Solver++ 2M: a 1-D Gaussian with its exact epsilon against DDIM, the multistep update
against a written-out reference, its step table, its history across passes, numpy vs torch,
and the pipeline, the CLI and the ONNX runtime driving it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from md_cli.main import build_cli
from md_plugins.samplers.ddim import SPACINGS, DDIMSampler
from md_plugins.samplers.dpm_solver import DPMSolverPlusPlusSampler
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.sampler import build_sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from tests.md_plugins.samplers.test_samplers import reference_tables
from tests.runs import run_pipeline

T = 1000
SCHEDULE = NoiseSchedule()


def dpm(n: int, **options) -> DPMSolverPlusPlusSampler:
    sampler = DPMSolverPlusPlusSampler(SCHEDULE, **options)
    sampler.set_timesteps(n)
    return sampler


def run(sampler, x, eps_of):
    """One pass over ``sampler.timesteps`` from x, with the eps ``eps_of(i, t, x)``."""
    for i, t in enumerate(sampler.timesteps.tolist()):
        x = sampler.step(eps_of(i, t, x), t, x)
    return x


def random_eps(seed: int, shape=(2, 6, 4), scale: float = 1.0):
    """A fixed eps per step: what makes a run of the solver checkable without a model."""
    draws = scale * np.random.default_rng(seed).standard_normal((T, *shape))

    def eps_of(i, t, x):
        if isinstance(x, torch.Tensor):
            return torch.from_numpy(draws[i]).to(x.dtype)
        return draws[i].astype(x.dtype)

    return eps_of


# a Gaussian with its exact epsilon -------------------------------------------------------

MU, S = 0.3, 0.5
ABAR = reference_tables()[2]


def exact_eps(x, t):
    """E[eps | x_t] when x_0 ~ N(MU, S^2): x_t and eps are jointly Gaussian."""
    a = ABAR[t]
    return np.sqrt(1 - a) * (x - np.sqrt(a) * MU) / (a * S**2 + 1 - a)


def gaussian_samples(sampler):
    """The sampler's samples of N(MU, S^2) from the exact marginal at its first label.

    Starting there, with noise standardised to mean 0 and std 1, leaves only the solver's
    discretisation error: a pass is an affine map of its start, so no sampling error is left,
    and there is no prior mismatch (the quadratic spacing starts at label 800, where x_T ~
    N(0, 1) would be off by sqrt(abar) MU = 0.012)."""
    z = np.random.default_rng(0).standard_normal(20_000)
    z = (z - z.mean()) / z.std()
    a = ABAR[int(sampler.timesteps[0])]
    x = np.sqrt(a) * MU + np.sqrt(a * S**2 + 1 - a) * z
    return run(sampler, x, lambda i, t, x: exact_eps(x, t))


# Measured relative std error (DPM-Solver++ / DDIM at eta 0): quadratic 10 steps +5.0% / -15.1%,
# 20 steps +1.7% / -7.5%; leading 10 steps -18.2% / -25.2%, 20 steps -4.0% / -13.3%. Each
# bound lies between the two, so a solver that fell back to first order fails it. The leading
# spacing's 10 steps stay far off: their last two steps span label 100 to the data (lambda
# 1.07 to 4.6 to +inf) in first order, a limit of the spacing that the quadratic one, dense
# near the data, does not have.
@pytest.mark.parametrize(
    ("spacing", "n", "bound"),
    [
        ("quadratic", 10, 0.06),
        ("quadratic", 20, 0.025),
        ("leading", 10, 0.2),
        ("leading", 20, 0.05),
    ],
)
def test_a_gaussian_comes_out_with_its_mean_and_closer_to_its_std_than_ddim(spacing, n, bound):
    ours = gaussian_samples(dpm(n, spacing=spacing, clip_x0=False))
    ddim = DDIMSampler(SCHEDULE, spacing=spacing, clip_x0=False)
    ddim.set_timesteps(n)
    theirs = gaussian_samples(ddim)
    # x = sqrt(abar) MU is a fixed point of both orders' steps: the mean is kept to rounding
    assert abs(ours.mean() - MU) < 1e-9
    error, ddim_error = abs(ours.std() / S - 1), abs(theirs.std() / S - 1)
    assert error <= bound < ddim_error


# the update against a written-out reference ----------------------------------------------


def reference_run(n, x, eps_of, *, clip, lower_order_final):
    """DPM-Solver++ 2M in plain float64 numpy, from the betas up, as diffusers writes the
    midpoint update: D1 = (m0 - m1) / r0, x_p = (sigma_p/sigma_s) x - alpha_p (e^-h - 1)
    (m0 + D1 / 2)."""
    abar = reference_tables()[2]
    labels = [i * T // n for i in range(n)][::-1]
    lowered = {0, n - 1} | ({n - 2} if lower_order_final else set())
    previous = None  # (lambda, x0) of the last step
    for i, t in enumerate(labels):
        alpha_s, sigma_s = np.sqrt(abar[t]), np.sqrt(1 - abar[t])
        eps = eps_of(i, t, x)
        m0 = (x - sigma_s * eps) / alpha_s
        if clip:
            m0 = np.clip(m0, -1, 1)
        if i == n - 1:
            return m0  # onto sigma = 0: x_p = alpha_p m0 with alpha_p = 1
        p = labels[i + 1]
        alpha_p, sigma_p = np.sqrt(abar[p]), np.sqrt(1 - abar[p])
        lambda_s = np.log(alpha_s) - np.log(sigma_s)
        h = np.log(alpha_p) - np.log(sigma_p) - lambda_s
        if i in lowered:
            D = m0
        else:
            lambda_q, m1 = previous
            D = m0 + 0.5 * (m0 - m1) / ((lambda_s - lambda_q) / h)
        x = (sigma_p / sigma_s) * x - alpha_p * (np.exp(-h) - 1) * D
        previous = (lambda_s, m0)
    raise AssertionError("unreachable: the last step returns")


@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("lower_order_final", [True, False])
def test_a_whole_pass_is_the_reference_multistep_update(clip, lower_order_final):
    x_T = np.random.default_rng(1).standard_normal((2, 6, 4))
    # eps of scale 3 pushes many predicted x0 out of [-1, 1], so clipping shows
    eps_of = random_eps(2, scale=3.0)
    sampler = dpm(10, clip_x0=clip, lower_order_final=lower_order_final)
    got = run(sampler, x_T, eps_of)
    expected = reference_run(10, x_T, eps_of, clip=clip, lower_order_final=lower_order_final)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)
    assert np.abs(expected).max() > 0.1 and np.isfinite(got).all()
    other = reference_run(10, x_T, eps_of, clip=not clip, lower_order_final=lower_order_final)
    assert np.abs(got - other).max() > 1e-2  # clip_x0 is honoured either way


def test_the_second_order_steps_change_the_pass():
    """Without this, a solver that took every step in first order would pass the reference
    test's lowered steps by accident: it does not match the 2M reference."""
    x_T = np.random.default_rng(3).standard_normal((2, 6, 4))
    eps_of = random_eps(4)
    got = run(dpm(10, clip_x0=False), x_T, eps_of)
    ddim = DDIMSampler(SCHEDULE, clip_x0=False)
    ddim.set_timesteps(10)
    assert np.abs(got - run(ddim, x_T, eps_of)).max() > 1e-2


@pytest.mark.parametrize("n", [1, 2, 3])
def test_with_no_second_order_step_left_it_is_ddim_at_eta_0(n):
    x_T = np.random.default_rng(5).standard_normal((2, 6, 4))
    eps_of = random_eps(6, scale=2.0)
    ddim = DDIMSampler(SCHEDULE)
    ddim.set_timesteps(n)
    np.testing.assert_allclose(
        run(dpm(n), x_T, eps_of), run(ddim, x_T, eps_of), rtol=1e-12, atol=1e-13
    )


def test_the_last_step_returns_the_clipped_x0_exactly():
    sampler = dpm(4)
    x = np.random.default_rng(7).standard_normal((2, 6, 4))
    eps_of = random_eps(8, scale=3.0)
    for i, t in enumerate(sampler.timesteps[:-1].tolist()):
        x = sampler.step(eps_of(i, t, x), t, x)
    eps = eps_of(3, 0, x)
    x0 = np.clip(SCHEDULE.eps_to_x0(x, 0, eps), -1, 1)
    np.testing.assert_array_equal(sampler.step(eps, 0, x), x0)


# the step table --------------------------------------------------------------------------


@pytest.mark.parametrize("spacing", ["leading", "quadratic"])
@pytest.mark.parametrize("n", [10, 20])
def test_the_timesteps_are_the_spacings(spacing, n):
    np.testing.assert_array_equal(dpm(n, spacing=spacing).timesteps, SPACINGS[spacing](T, n))
    assert dpm(n, spacing=spacing).timesteps[-1] == 0  # so step n - 1 lands on sigma 0.01


@pytest.mark.parametrize(
    ("n", "lower_order_final", "orders"),
    [
        (10, True, (1,) + (2,) * 7 + (1, 1)),
        (10, False, (1,) + (2,) * 8 + (1,)),
        (20, True, (1,) + (2,) * 17 + (1, 1)),
        (20, False, (1,) + (2,) * 18 + (1,)),
        (1, True, (1,)),
        (2, True, (1, 1)),
        (3, True, (1, 1, 1)),
        (3, False, (1, 2, 1)),
    ],
)
def test_which_steps_are_first_order(n, lower_order_final, orders):
    sampler = dpm(T, lower_order_final=lower_order_final)
    sampler.set_timesteps(n)
    assert sampler.step_orders == orders


# history across passes -------------------------------------------------------------------


def test_a_second_pass_or_an_abandoned_one_leaves_no_history():
    x_a, x_b = np.random.default_rng(9).standard_normal((2, 2, 6, 4))
    eps_of = random_eps(10)
    fresh = run(dpm(10), x_b, eps_of)
    reused = dpm(10)
    run(reused, x_a, eps_of)
    np.testing.assert_array_equal(run(reused, x_b, eps_of), fresh)
    # a pass given up half-way: the next one starts at timesteps[0] afresh
    labels = reused.timesteps.tolist()
    for i, t in enumerate(labels[:5]):
        x_a = reused.step(eps_of(i, t, x_a), t, x_a)
    np.testing.assert_array_equal(run(reused, x_b, eps_of), fresh)
    # and so after set_timesteps (to the same count, even)
    reused.step(eps_of(0, labels[0], x_a), labels[0], x_a)
    reused.set_timesteps(10)
    with pytest.raises(MdError, match="a pass starts at timesteps\\[0\\] = 900"):
        reused.step(eps_of(1, labels[1], x_a), labels[1], x_a)


@pytest.mark.parametrize(
    ("done", "then"),
    [
        ([], 800),  # a fresh sampler must start at timesteps[0]
        ([900], 700),  # a label skipped
        ([900, 800], 800),  # a label repeated
        (list(range(900, -1, -100)), 0),  # after the last step, only a restart
    ],
)
def test_a_step_out_of_order_is_refused(done, then):
    sampler = dpm(10)
    x, eps = np.random.default_rng(11).standard_normal((2, 2, 6, 4))
    for t in done:
        x = sampler.step(eps, t, x)
    with pytest.raises(MdError, match="step through sampler.timesteps in order") as caught:
        sampler.step(eps, then, x)
    assert "\n" not in str(caught.value)
    assert str(caught.value).startswith(f"DPM-Solver++ got a step at label {then}, but ")


# numpy and torch -------------------------------------------------------------------------

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_numpy_and_torch_give_the_same_pass_and_torch_keeps_dtype_and_device(device):
    x_T = np.random.default_rng(12).standard_normal((2, 6, 4))
    eps_of = random_eps(13, scale=2.0)
    sampler = dpm(10)
    expected = run(sampler, x_T, eps_of)
    got = run(sampler, torch.from_numpy(x_T).to(device), lambda i, t, x: eps_of(i, t, x).to(device))
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    assert got.device.type == device
    np.testing.assert_allclose(got.cpu().numpy(), expected, rtol=1e-12, atol=1e-13)
    single = run(
        sampler,
        torch.from_numpy(x_T).float().to(device),
        lambda i, t, x: eps_of(i, t, x).to(device),
    )
    assert single.dtype == torch.float32 and single.device.type == device
    as_float32 = run(sampler, x_T.astype(np.float32), eps_of)
    assert as_float32.dtype == np.float32
    np.testing.assert_allclose(single.cpu().numpy(), as_float32, rtol=1e-5, atol=1e-5)


def test_it_is_deterministic_and_leaves_the_global_rng_alone():
    x_T = np.random.default_rng(14).standard_normal((2, 6, 4))
    eps_of = random_eps(15)
    np.random.seed(0)
    state = np.random.get_state()[1].copy()
    sampler = dpm(10)
    plain = run(sampler, x_T, eps_of)
    for i, t in enumerate(sampler.timesteps.tolist()):
        x_T = sampler.step(eps_of(i, t, x_T), t, x_T, generator=np.random.default_rng(i))
    np.testing.assert_array_equal(x_T, plain)
    np.testing.assert_array_equal(np.random.get_state()[1], state)
    assert sampler.deterministic


def test_the_module_imports_and_samples_without_torch():
    code = """
import sys
sys.modules['torch'] = None  # every 'import torch' now fails
import numpy as np
from md_plugins.samplers.dpm_solver import DPMSolverPlusPlusSampler
from mdcore.diffusion.loop import generate
from mdcore.diffusion.schedule import NoiseSchedule
sampler = DPMSolverPlusPlusSampler(NoiseSchedule())
sampler.set_timesteps(6)
x_T = np.random.default_rng(0).standard_normal((2, 5, 4)).astype(np.float32)
x = generate(lambda x, t: 0.1 * x, sampler, x_T)
assert x.dtype == np.float32 and np.isfinite(x).all()
print("sampled without torch")
"""
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "sampled without torch" in result.stdout


# options ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "hint"),
    [({"spacing": "trailing"}, "spacing 'trailing'"), ({"lower_order_final": 1}, "true or false")],
)
def test_bad_options_are_refused(options, hint):
    with pytest.raises(MdError, match=hint):
        DPMSolverPlusPlusSampler(SCHEDULE, **options)


def test_eta_does_not_apply():
    with pytest.raises(FieldError, match="does not apply to the dpm-solver-pp sampler") as caught:
        build_sampler("dpm-solver-pp", DPMSolverPlusPlusSampler, SCHEDULE, {"eta": 0.0})
    assert (caught.value.field, caught.value.value) == ("eta", 0.0)


def test_build_sampler_passes_the_options_on():
    options = {"spacing": "quadratic", "lower_order_final": False, "clip_x0": False}
    sampler = build_sampler("dpm-solver-pp", DPMSolverPlusPlusSampler, SCHEDULE, options)
    assert (sampler.spacing, sampler.lower_order_final, sampler.clip_x0) == (
        "quadratic",
        False,
        False,
    )


# through the pipeline, the CLI and the runtime -------------------------------------------


def test_md_sample_with_it_is_deterministic(tiny_unet_run, tmp_path):
    """Three samples in batches of 2 with refinement: four passes of one sampler object, each
    of which must start afresh, and the same files twice."""
    args = ["--n", "3", "--batch", "2", "--steps", "4", "--sampler", "dpm-solver-pp"]
    for name in ("a", "b"):
        out = tmp_path / name
        result = CliRunner().invoke(
            build_cli(),
            ["sample", str(tiny_unet_run), "--out", str(out), "--device", "cpu", "--no-preview"]
            + args,
        )
        assert result.exit_code == 0, result.output
    log = (tmp_path / "a" / "samples.jsonl").read_text()
    lines = [json.loads(line) for line in log.splitlines()]
    assert [(line["sampler"], line["steps"]) for line in lines] == [("dpm-solver-pp", 4)] * 3
    files = sorted(p.name for p in (tmp_path / "a").glob("sample_*"))
    assert files and any(name.endswith(".obj") for name in files)
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_the_onnx_runtime_samples_what_the_torch_pipeline_does(tiny_unet_run, tmp_path):
    from md_exporters.export import export_onnx
    from md_exporters.runtime import OnnxModel

    onnx = tmp_path / "model.onnx"
    export_onnx(tiny_unet_run, onnx)
    config = {"sampler": "dpm-solver-pp", "steps": 4, "batch": 2}
    ours = OnnxModel.load(onnx).pipeline(SampleConfig(**config)).states([3, 4, 5])
    theirs = run_pipeline(tiny_unet_run, **config).states([3, 4, 5])
    np.testing.assert_array_equal(ours[..., 0], theirs[..., 0])
    np.testing.assert_allclose(ours[..., 1:], theirs[..., 1:], rtol=0, atol=1e-3)
    assert not np.array_equal(ours[0], ours[1])
