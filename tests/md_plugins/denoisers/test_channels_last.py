"""The U-Net's channels-last GroupNorm and attention output (CUDA paths, run here on CPU
tensors too): the same functions as torch's, in the volume's memory order."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import md_plugins.denoisers.unet3d_network as network
from md_plugins.denoisers import channels_last as cl
from md_plugins.denoisers.unet3d import UNet3DConfig
from md_plugins.denoisers.unet3d_network import UNet3D
from md_plugins.grids.bcc import bcc_grid

CL = torch.channels_last_3d


def volume(shape, seed=0, dtype=torch.float32):
    """An NDHWC volume whose channels have means far from 0 and unequal spreads, so a group's
    variance is not the mean of its channels' variances."""
    g = torch.Generator().manual_seed(seed)
    b, c = shape[:2]
    x = torch.randn(shape, generator=g) * torch.linspace(0.5, 3.0, c)[:, None, None, None]
    x = x + torch.linspace(-4.0, 6.0, c)[:, None, None, None]
    return x.to(dtype).contiguous(memory_format=CL)


def counted_moments(monkeypatch) -> list[int]:
    """Counts the calls of :func:`cl.group_norm_from_moments` from here on."""
    calls = []
    moments = cl.group_norm_from_moments
    monkeypatch.setattr(cl, "group_norm_from_moments", lambda *a: calls.append(1) or moments(*a))
    return calls


def tiny_unet(grid, device="cpu"):
    torch.manual_seed(0)
    model = UNet3D(grid, UNet3DConfig.preset("tiny")).eval().to(device)
    torch.nn.init.normal_(model.out[-1].weight, std=0.1)
    return model


def norms(model) -> int:
    return sum(isinstance(m, cl.GroupNorm) for m in model.modules())


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_group_norm_from_moments_is_group_norm_in_value_and_gradient(dtype):
    x = volume((2, 12, 5, 4, 3), dtype=dtype).requires_grad_()
    weight = torch.linspace(0.5, 2.0, 12, requires_grad=True)
    bias = torch.linspace(-1.0, 1.0, 12, requires_grad=True)
    out = cl.group_norm_from_moments(x, 3, weight, bias, 1e-5)
    ref_x = x.detach().float().requires_grad_()
    ref = F.group_norm(ref_x, 3, weight, bias, 1e-5)
    assert out.dtype == torch.float32 and out.is_contiguous(memory_format=CL)
    assert torch.allclose(out, ref, atol=2e-5)
    probe = torch.randn(ref.shape, generator=torch.Generator().manual_seed(1))
    grads = torch.autograd.grad((out * probe).sum(), (x, weight, bias))
    expected = torch.autograd.grad((ref * probe).sum(), (ref_x, weight, bias))
    tolerance = {"rtol": 8e-3, "atol": 1e-3} if dtype == torch.bfloat16 else {"atol": 1e-4}
    for got, want in zip(grads, expected, strict=True):  # the bf16 input's gradient is bf16
        assert torch.allclose(got.float(), want, **tolerance)


def test_group_norm_from_moments_gives_group_norms_dtype():
    x = volume((2, 8, 3, 3, 3), dtype=torch.bfloat16)
    weight, bias = torch.ones(8), torch.zeros(8)
    assert cl.group_norm_from_moments(x, 4, weight, bias, 1e-5).dtype == torch.float32
    half = (weight.bfloat16(), bias.bfloat16())
    out = cl.group_norm_from_moments(x, 4, *half, 1e-5)  # bf16 weights, no autocast
    assert out.dtype == torch.bfloat16
    assert torch.allclose(out.float(), F.group_norm(x, 4, *half, 1e-5).float(), atol=2e-2)
    x64 = volume((2, 8, 3, 3, 3), dtype=torch.float64)
    got = cl.group_norm_from_moments(x64, 4, weight.double(), bias.double(), 1e-5)
    assert got.dtype == torch.float64
    assert torch.allclose(got, F.group_norm(x64, 4, weight.double(), bias.double(), 1e-5))


def test_heads_to_volume_puts_head_h_channel_i_at_channel_h_times_width_plus_i():
    b, heads, width, d = 2, 3, 4, 3
    y = torch.randn(b, heads, d**3, width)
    shape = torch.Size([b, heads * width, d, d, d])
    first, last = (cl.heads_to_volume(y, shape, layout) for layout in (False, True))
    assert first.is_contiguous() and last.is_contiguous(memory_format=CL)
    assert torch.equal(first, last)
    cell = (1, 2, 0)
    n = cell[0] * d * d + cell[1] * d + cell[2]
    assert torch.equal(last[1, 2 * width + 3][cell], y[1, 2, n, 3])


def test_the_group_norm_is_torchs_on_a_cpu_with_torchs_state_dict():
    x = volume((2, 8, 4, 4, 4))
    norm, ref = cl.GroupNorm(4, 8), nn.GroupNorm(4, 8)
    assert list(norm.state_dict()) == list(ref.state_dict())
    assert cl.is_ndhwc(x) and not cl.cuda_channels_last(x)
    assert not cl.is_ndhwc(x.contiguous())
    assert not cl.is_ndhwc(torch.zeros(2, 1, 4, 4, 4).contiguous(memory_format=CL))  # both
    assert torch.equal(norm(x), ref(x))


def test_the_unet_computes_the_same_through_the_channels_last_paths(monkeypatch):
    # the whole network with every channels-last path taken, as on CUDA, against torch's;
    # every GroupNorm gets its input NDHWC, which CPU convolutions need not hand back (one
    # thread's do not)
    grid = bcc_grid(8)
    model = tiny_unet(grid).to(memory_format=CL)
    for norm in filter(lambda m: isinstance(m, cl.GroupNorm), model.modules()):
        norm.register_forward_pre_hook(lambda _, args: (args[0].contiguous(memory_format=CL),))
    x = torch.randn(2, grid.num_verts, 4)
    t = torch.tensor([3, 700])
    calls = counted_moments(monkeypatch)
    with torch.no_grad():
        expected = model(x, t)
        # the CUDA paths without the device test
        monkeypatch.setattr(cl, "cuda_channels_last", cl.is_ndhwc)
        monkeypatch.setattr(network, "cuda_channels_last", cl.is_ndhwc)
        got = model(x, t)
    assert len(calls) == norms(model)
    assert torch.allclose(got, expected, atol=1e-5)
    assert expected.abs().max() > 0.1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_on_cuda_the_channels_last_unet_takes_md_paths_and_matches_channels_first(monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    grid = bcc_grid(16)
    first = tiny_unet(grid, "cuda")
    last = copy.deepcopy(first).to(memory_format=CL)
    x = torch.randn(2, grid.num_verts, 4, device="cuda")
    t = torch.tensor([3, 700], device="cuda")
    calls = counted_moments(monkeypatch)
    with torch.no_grad():
        expected = first(x, t)
        assert calls == []
        got = last(x, t)
    assert len(calls) == norms(last)
    assert torch.allclose(got, expected, atol=1e-5)
    assert expected.abs().max() > 0.1
