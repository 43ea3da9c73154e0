from click.testing import CliRunner

from md_cli.main import build_cli


def test_bench_sample_prints_a_row_per_sampler():
    args = ["bench", "sample", "--res", "8", "--preset", "tiny", "--sampler", "ddim", "ddpm"]
    args += ["--steps", "2", "3", "--batch", "2", "--device", "cpu"]
    result = CliRunner().invoke(build_cli(), args)
    assert result.exit_code == 0, result.output
    header, *rows = [line.split() for line in result.stdout.strip().splitlines()]
    assert header[:4] == ["grid", "denoiser", "sampler", "steps"]
    assert [(r[0], r[1], r[2], r[3]) for r in rows] == [
        ("bcc-8", "unet3d/tiny", "ddim", "2"),
        ("bcc-8", "unet3d/tiny", "ddpm", "3"),
    ]
    for row in rows:
        per_batch, per_shape = float(row[7]), float(row[8])
        assert per_batch > 0 and abs(per_shape - per_batch / 2) <= 0.001


def test_bench_sample_needs_matching_steps():
    args = ["bench", "sample", "--res", "8", "--preset", "tiny", "--sampler", "ddim", "ddpm"]
    result = CliRunner().invoke(build_cli(), [*args, "--steps", "1", "2", "3"])
    assert result.exit_code == 1 and "one --steps value or one per sampler" in result.output
