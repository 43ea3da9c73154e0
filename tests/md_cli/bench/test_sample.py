import torch
from click.testing import CliRunner

from md_cli.bench.sample import time_sampling
from md_cli.main import build_cli
from mdcore import registry
from mdcore.diffusion.torch_pipeline import TorchPredictor


def test_bench_sample_prints_a_row_per_sampler():
    args = ["bench", "sample", "--res", "8", "--preset", "tiny", "--sampler", "ddim", "ddpm"]
    args += ["--steps", "2", "3", "--batch", "2", "--device", "cpu"]
    result = CliRunner().invoke(build_cli(), args)
    assert result.exit_code == 0, result.output
    header, *rows = [line.split() for line in result.stdout.strip().splitlines()]
    assert header[:4] == ["grid", "denoiser", "sampler", "steps"]
    assert header[6:12] == ["passes", "device", "s/batch", "s/shape", "ms/step", "steady"]
    assert [(r[0], r[1], r[2], r[3]) for r in rows] == [
        ("bcc-8", "unet3d/tiny", "ddim", "2"),
        ("bcc-8", "unet3d/tiny", "ddpm", "3"),
    ]
    for row, steps in zip(rows, (2, 3), strict=True):
        assert row[6] == "1"
        per_batch, per_shape, ms_step, steady = map(float, row[8:12])
        assert per_batch > 0 and abs(per_shape - per_batch / 2) <= 0.001
        assert abs(steady - ms_step * 1e-3 * steps / 2) <= 0.001 + 0.0005 * steps


def test_time_sampling_times_every_step():
    grid = registry.get("grid", "bcc")(resolution=8)
    factory = registry.get("denoiser", "unet3d")
    model = factory(grid, factory.config_class.preset("tiny")).eval()
    calls = []
    model.register_forward_pre_hook(lambda module, args: calls.append(args[1]))
    laps = time_sampling(TorchPredictor(model), grid, "ddim", 5, 2, torch.device("cpu"))
    # the batch check's one call at batch 1 and the warm-up's one call (both untimed), then
    # one lap per timed call
    assert [len(t) for t in calls[:2]] == [1, 2]
    assert len(calls) == 7 and len(laps) == 5 and all(lap > 0 for lap in laps)
    calls.clear()
    laps = time_sampling(TorchPredictor(model), grid, "ddim", 5, 2, torch.device("cpu"), True)
    # with refinement: the check, the warm-up's two passes of one step, then both passes' steps
    assert len(calls) == 13 and len(laps) == 10 and all(lap > 0 for lap in laps)


def test_bench_sample_needs_matching_steps():
    args = ["bench", "sample", "--res", "8", "--preset", "tiny", "--sampler", "ddim", "ddpm"]
    result = CliRunner().invoke(build_cli(), [*args, "--steps", "1", "2", "3"])
    assert result.exit_code == 1 and "one --steps value or one per sampler" in result.output
