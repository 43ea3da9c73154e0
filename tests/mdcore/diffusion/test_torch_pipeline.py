"""A run as a pipeline: the torch network as its predictor (no autograd, bf16 when asked, x's
dtype out), the sampler and extractor resolved once by from_run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from md_plugins.grids.bcc import build
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.torch_pipeline import TorchPredictor, from_run
from mdcore.errors import MdError
from mdcore.registry import UnknownComponentError
from mdcore.train.checkpoint import load_checkpoint


class Scale(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.tensor(0.5))

    def forward(self, x, t):
        return x * self.weight + t[:, None, None].to(x.dtype) / 1000


def test_the_predictor_runs_without_autograd_and_returns_x_dtype():
    x = torch.randn(2, 5, 4)
    t = torch.tensor([3, 900])
    for precision in ("fp32", "bf16"):
        eps = TorchPredictor(Scale(), precision=precision)(x, t)
        assert eps.dtype == torch.float32 and not eps.requires_grad
        torch.testing.assert_close(eps, x * 0.5 + t[:, None, None] / 1000, rtol=2e-2, atol=1e-2)
    exact = TorchPredictor(Scale())(x, t)
    torch.testing.assert_close(exact, x * 0.5 + t[:, None, None] / 1000)
    with pytest.raises(MdError, match="precision='fp8': use one of fp32, bf16"):
        TorchPredictor(Scale(), precision="fp8")


def test_the_predictor_moves_host_arrays_to_its_device_and_back():
    predictor = TorchPredictor(Scale())
    values = np.arange(6, dtype=np.float32).reshape(2, 3)
    tensor = predictor.asarray(values)
    assert isinstance(tensor, torch.Tensor) and tensor.device.type == "cpu"
    np.testing.assert_array_equal(predictor.numpy(tensor * 2), values * 2)


def test_from_run_resolves_auto_once_and_records_where_samples_come_from(tiny_unet_run):
    pipeline = from_run(tiny_unet_run, SampleConfig(steps=3))
    checkpoint = load_checkpoint(tiny_unet_run)
    assert pipeline.config.sampler == "dpm-solver-pp" and pipeline.sampler.deterministic
    assert pipeline.about == {"run": str(tiny_unet_run), "step": checkpoint.config.step}
    assert pipeline.grid.key == checkpoint.grid.key
    assert pipeline.deform_scale == checkpoint.config.deform_scale
    assert len(pipeline.sampler.timesteps) == 3
    with pytest.raises(UnknownComponentError, match="unknown sampler 'bogus'; known: ddim"):
        from_run(tiny_unet_run, SampleConfig(sampler="bogus"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_sampling_runs_the_unet_channels_last_with_the_same_eps():
    """TorchPredictor makes 3-D convolution weights channels-last on CUDA (cuDNN's faster
    layout without autograd); the U-Net follows its weights, and predicts the same noise."""
    from md_plugins.denoisers.unet3d import UNet3DConfig
    from md_plugins.denoisers.unet3d_network import UNet3D

    grid = build(16)
    torch.manual_seed(0)
    model = UNet3D(grid, UNet3DConfig.preset("tiny")).cuda().eval()
    torch.nn.init.normal_(model.out[-1].weight, std=0.1)
    x = torch.randn(2, grid.num_verts, 4, device="cuda")
    t = torch.tensor([5, 900], device="cuda")
    with torch.no_grad():
        before = model(x, t)
    predict = TorchPredictor(model)
    assert model.conv_in.weight.is_contiguous(memory_format=torch.channels_last_3d)
    after = predict(x, t)
    # cuDNN's convolutions run in TF32 and pick other algorithms per layout
    assert (after - before).norm() <= 1e-2 * before.norm() and before.abs().max() > 0.01


class Skip(torch.nn.Module):
    """Three layers on [B, V, 4], the first's output kept for the last, as a U-Net's skip."""

    def __init__(self) -> None:
        super().__init__()
        self.first = torch.nn.Linear(4, 8)
        self.second = torch.nn.Linear(8, 16)
        self.third = torch.nn.Linear(16, 8)

    def forward(self, x, t):
        kept = self.first(x)
        return self.third(self.second(kept)) + kept


def test_the_batch_check_counts_the_layer_outputs_alive_at_once(monkeypatch):
    import mdcore.diffusion.torch_pipeline as torch_pipeline

    predictor = TorchPredictor(Skip())
    vertices = 10
    # at the third layer: x, the kept skip, the second's output and the third's, float32
    assert predictor._live_bytes_a_shape(vertices) == vertices * (4 + 8 + 16 + 8) * 4
    shape = vertices * 36 * 4
    monkeypatch.setattr(torch_pipeline, "host_free_bytes", lambda: 5 * shape)
    predictor.check_batch(5, vertices)
    with pytest.raises(MdError, match=r"batch=6: .* at most 5$"):
        predictor.check_batch(6, vertices)
    monkeypatch.setattr(torch_pipeline, "host_free_bytes", lambda: None)
    predictor.check_batch(10**9, vertices)  # where free memory is unknown, nothing is refused
    assert not predictor.network.first._forward_hooks  # the measuring hooks are gone
