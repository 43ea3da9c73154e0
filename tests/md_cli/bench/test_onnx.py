"""md bench onnx: per-call times of torch and onnxruntime, their ratio, the runtime per mesh."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from md_cli.main import build_cli


def test_bench_onnx_tables(tiny_unet_run):
    args = ["bench", "onnx", str(tiny_unet_run), "--batch", "1", "3", "--threads", "1"]
    result = CliRunner().invoke(build_cli(), [*args, "--repeats", "2", "--steps", "2"])
    assert result.exit_code == 0, result.output
    calls, runtime = (block.splitlines() for block in result.stdout.strip().split("\n\n"))
    assert calls[0].split() == ["batch", "threads", "torch", "ms", "ort", "ms", "ort/torch"]
    assert [row.split()[:2] for row in calls[1:]] == [["1", "1"], ["3", "1"]]
    for row in calls[1:]:
        torch_ms, ort_ms = float(row.split()[2]), float(row.split()[3])
        ratio = float(row.split()[4].removesuffix("x"))
        assert torch_ms > 0 and ort_ms > 0
        # times are printed to 0.01 ms and the ratio to 0.01: bound the exact ratio by both
        low = (ort_ms - 0.005) / (torch_ms + 0.005) - 0.005
        high = (ort_ms + 0.005) / (torch_ms - 0.005) + 0.005
        assert low <= ratio <= high
    header, row = runtime
    assert header.split()[:3] == ["n", "sampler", "steps"]
    n, sampler, steps, sample, extract, total = row.split()[:6]
    assert (n, sampler, steps) == ("2", "dpm-solver-pp", "2")  # auto
    assert float(sample) > 0 and float(extract) > 0
    assert abs(float(total) - float(sample) - float(extract)) <= 0.00015
    assert row.endswith("2 of 2 non-empty")


def test_an_unknown_sampler_is_refused_before_the_export(tiny_unet_run, monkeypatch):
    import md_exporters.export

    monkeypatch.setattr(md_exporters.export, "export_onnx", lambda *a: pytest.fail("exported"))
    result = CliRunner().invoke(
        build_cli(), ["bench", "onnx", str(tiny_unet_run), "--sampler", "x"]
    )
    assert result.exit_code == 1
    assert result.output.splitlines()[-1].startswith("Error: unknown sampler 'x'")
