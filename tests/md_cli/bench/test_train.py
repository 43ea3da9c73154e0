"""``md bench train``: the table on random grids, FLOPs counted, CPU peaks unknown."""

from __future__ import annotations

import re

import torch
from click.testing import CliRunner

from md_cli.bench.train import activation_bytes, known_peak
from md_cli.main import build_cli
from mdcore.torch_threads import one_torch_thread


def test_table_has_one_row_per_setting_with_flops_and_no_cpu_peak():
    with one_torch_thread():
        result = CliRunner().invoke(
            build_cli(),
            ["bench", "train", "--denoiser", "gnn", "--preset", "tiny", "--res", "8"]
            + ["--batch", "1", "2", "--steps", "2", "--warmup", "1", "--device", "cpu"],
        )
    assert result.exit_code == 0, result.output
    # columns are two or more spaces apart; "peak MiB" holds one
    header, *rows = [re.split(r"\s{2,}", line) for line in result.stdout.strip().splitlines()]
    assert header == [
        *("grid", "denoiser", "batch", "precision", "compile", "device", "ms/step"),
        *("samples/s", "peak MiB", "act MiB", "GFLOP/step", "TFLOP/s", "MFU", "peak TFLOP/s"),
    ]
    assert [row[:3] for row in rows] == [["bcc-8", "gnn/tiny", "1"], ["bcc-8", "gnn/tiny", "2"]]
    one, two = (float(row[10]) for row in rows)
    # per-sample FLOPs double; the edge-offset embedding is shared by the batch
    assert one > 0 and 1.5 * one < two < 2 * one
    for row in rows:
        assert float(row[6]) > 0 and row[8] == "-"  # no CUDA memory on the CPU
        assert row[12:] == ["-", "- (unknown)"]  # MFU and peak
    # activations grow with the batch; the edge-offset embedding is shared
    act_one, act_two = (float(row[9]) for row in rows)
    assert act_one > 0 and 1.5 * act_one < act_two <= 2 * act_one


def test_peaks_come_from_the_device_name_and_precision(monkeypatch):
    assert known_peak(torch.device("cpu"), "bf16") is None
    cuda = torch.device("cuda", 0)
    names = {
        "NVIDIA H100 80GB HBM3": (989.0, "bf16"),
        "NVIDIA H100 PCIe": (756.0, "bf16"),
        "NVIDIA H200": (989.0, "bf16"),
        "NVIDIA GeForce RTX 3060": None,
    }
    for name, expected in names.items():
        monkeypatch.setattr(torch.cuda, "get_device_name", lambda _device, name=name: name)
        assert known_peak(cuda, "bf16") == expected, name
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", True)
    assert known_peak(cuda, "fp32") is None  # still the GeForce
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda _device: "NVIDIA H200")
    assert known_peak(cuda, "fp32") == (494.0, "tf32")  # cuDNN runs fp32 convs as TF32
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    assert known_peak(cuda, "fp32") == (67.0, "fp32")


def test_an_unknown_preset_is_one_error_line_before_any_timing():
    result = CliRunner().invoke(
        build_cli(),
        ["bench", "train", "--denoiser", "gnn", "--preset", "paper", "--res", "8", "16"]
        + ["--device", "cpu"],
    )
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        "Error: unknown GNNConfig preset 'paper'; known presets: small, tiny"
    ]


def test_activation_bytes_are_what_a_forward_keeps_for_its_backward():
    # w * x keeps x for the weight's gradient, sin keeps its input, the loss's square the
    # output; the weight is not counted
    class Scale(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(1))

        def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return (self.w * x).sin()

    x = torch.randn(3, 100, 4)
    # three tensors of 1,200 float32 each; the float() of the loss is a no-op
    assert activation_bytes(Scale(), x) == 3 * x.numel() * 4
