"""md bench onnx: per-call times of torch and onnxruntime, their ratio, the runtime per mesh."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from md_cli.main import build_cli


def test_bench_onnx_tables(tiny_unet_run):
    args = ["bench", "onnx", str(tiny_unet_run), "--batch", "1", "3", "--threads", "1"]
    result = CliRunner().invoke(build_cli(), [*args, "--repeats", "2", "--steps", "2", "--n", "2"])
    assert result.exit_code == 0, result.output
    assert "auto picks the cpu provider" in result.stderr  # the only one installed here
    calls, generation = (block.splitlines() for block in result.stdout.strip().split("\n\n"))
    assert calls[0].split() == ["provider", "batch", "torch", "ms", "ort", "ms", "ort/torch"]
    assert [row.split()[:2] for row in calls[1:]] == [["cpu", "1"], ["cpu", "3"]]
    for row in calls[1:]:
        torch_ms, ort_ms = float(row.split()[2]), float(row.split()[3])
        ratio = float(row.split()[4].removesuffix("x"))
        assert torch_ms > 0 and ort_ms > 0
        # times are printed to 0.01 ms and the ratio to 0.01: bound the exact ratio by both
        low = (ort_ms - 0.005) / (torch_ms + 0.005) - 0.005
        high = (ort_ms + 0.005) / (torch_ms - 0.005) + 0.005
        assert low <= ratio <= high
    header, *rows = generation
    assert header.split()[:4] == ["path", "n", "sampler", "steps"]
    totals = []
    for row, path in zip(rows, (["torch"], ["ort", "cpu"]), strict=True):
        cells = row.split()
        assert cells[: len(path)] == path
        n, sampler, steps, sample, extract, write, total, ratio = cells[len(path) : len(path) + 8]
        assert (n, sampler, steps) == ("2", "dpm-solver-pp", "2")  # auto
        assert min(float(sample), float(extract), float(write)) > 0
        assert abs(float(total) - float(sample) - float(extract) - float(write)) <= 0.0015
        assert row.endswith("2 of 2 non-empty")
        totals.append((float(total), float(ratio.removesuffix("x"))))
    (torch_total, one), (ort_total, ratio) = totals
    assert one == 1.0 and abs(ratio - ort_total / torch_total) <= 0.01 + 0.001 / torch_total


def test_an_unknown_provider_is_one_line_before_the_export(tiny_unet_run, monkeypatch):
    import md_exporters.export

    monkeypatch.setattr(md_exporters.export, "export_onnx", lambda *a: pytest.fail("exported"))
    result = CliRunner().invoke(
        build_cli(), ["bench", "onnx", str(tiny_unet_run), "--provider", "tpu"]
    )
    assert result.exit_code == 1
    assert result.output.splitlines()[-1] == (
        "Error: unknown provider 'tpu'; use one of auto, cpu, openvino, openvino-native"
    )


def test_an_unknown_sampler_is_refused_before_the_export(tiny_unet_run, monkeypatch):
    import md_exporters.export

    monkeypatch.setattr(md_exporters.export, "export_onnx", lambda *a: pytest.fail("exported"))
    result = CliRunner().invoke(
        build_cli(), ["bench", "onnx", str(tiny_unet_run), "--sampler", "x"]
    )
    assert result.exit_code == 1
    assert result.output.splitlines()[-1].startswith("Error: unknown sampler 'x'")
