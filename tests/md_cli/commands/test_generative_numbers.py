"""Numbers of what the generative verbs wrote, not just that they wrote it: the bundled model's
samples are whole chairs, its network reads the timestep, and md train's EMA file holds the
running average of the weights, not the weights."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from md_cli.main import build_cli
from mdcore.torch_threads import one_torch_thread
from tests.runs import record_state

#: md sample's default of the bundled model (DPM-Solver++, 10 steps), four seeds
SAMPLES = 4


@pytest.fixture(scope="module")
def cli():
    return build_cli()


@pytest.fixture(scope="module")
def bundled_samples(cli, tmp_path_factory):
    """``md sample --n 4`` without RUN: the bundled chair model (R=24)."""
    out = tmp_path_factory.mktemp("bundled-samples")
    args = ["sample", "--n", str(SAMPLES), "--no-preview", "--device", "cpu", "-o", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    return out


def test_the_bundled_models_samples_are_whole_chairs(bundled_samples):
    """Each sample is what md eval counts valid (watertight, its largest part 95% of the
    area, inside the grid's [-0.5, 0.5]^3) and has a chair's box: md shapes' chairs stand
    Y-up, their height (seat 0.40..0.50 plus back 0.28..0.50) the longest side, which md fit
    scaled to 0.9; the seat is 0.38..0.56 wide and deep, so at least 0.34 once scaled.

    The bundled model's four measured 0.91..0.93 high, 0.52..0.57 wide, 0.49..0.55 deep,
    all valid. With the U-Net's time embedding zeroed, seed 2 came out a chair 0.65 high
    (the other three whole, only rougher); told t = 0 at every step, seed 0 came out
    fragmented. The test below checks the timestep directly."""
    from mdcore.eval.validity import failures
    from mdcore.geometry.mesh_io import load_mesh

    lines = [json.loads(x) for x in (bundled_samples / "samples.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == list(range(SAMPLES))
    for line in lines:
        assert line["mesh"] is not None and line["faces"] > 500, line
        mesh = load_mesh(bundled_samples / line["mesh"], normalize=False)
        assert failures(mesh) == (), (line["mesh"], failures(mesh))
        used = mesh.verts[mesh.faces.unique()].numpy()
        width, height, depth = used.max(0) - used.min(0)
        assert 0.85 <= height <= 0.97, (line["mesh"], height)
        assert 0.3 <= width < height and 0.3 <= depth < height, (line["mesh"], width, depth)


def test_the_bundled_network_reads_the_timestep(bundled_samples):
    """The trained network, given its samples noised to t = 600 and 950, predicts the noise
    several times better told the true t than told t = 30 (measured: 10x and 34x): it reads
    the time embedding. A network that ignored it would predict the same either way."""
    from md_models import bundled_run
    from mdcore.train.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(bundled_run())
    x0 = record_state(bundled_samples / "sample_0000.safetensors")[None].expand(2, -1, -1)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([600, 950])
    x_t = checkpoint.schedule.q_sample(x0, t, noise)
    with torch.no_grad():  # one call: each noised sample told its t, then told 30
        eps = checkpoint.model(torch.cat([x_t, x_t]), torch.cat([t, torch.full_like(t, 30)]))
    error = ((eps - torch.cat([noise, noise])) ** 2).mean(dim=(1, 2))
    right, wrong = error[:2], error[2:]
    assert (right < 0.5 * wrong).all(), (right, wrong)


# md train: the EMA file --------------------------------------------------------------------


def test_the_ema_file_is_the_running_average_of_the_weights(cli, tmp_path):
    """md train with --ema-decay 0.2 and a checkpoint every step: each step's ema.safetensors
    is the last one moved toward that step's model.safetensors by 1 - d, d the update's
    decay min(0.2, (1 + u) / (10 + u)) (u = the update's 0-based number, so 0.18, 0.2, 0.2
    after the first), computed here from the written files; and it is not the weights."""
    from tests.mdcore.train.helpers import write_dataset

    data = write_dataset(tmp_path / "data", count=3)
    run = tmp_path / "run"
    args = ["train", str(data), "--out", str(run), "--denoiser", "unet3d", "--preset", "tiny"]
    # no warm-up and a large rate: the weights move by ~1e-2 a step, far above the rounding
    args += ["--batch", "2", "--steps", "4", "--checkpoint-every", "1", "--keep", "4"]
    args += ["--ema-decay", "0.2", "--lr", "1e-2", "--warmup", "0", "--device", "cpu"]
    with one_torch_thread():
        result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output

    def files(step: int) -> tuple[dict, dict]:
        folder = run / "checkpoints" / f"step-{step:08d}"
        return load_file(folder / "model.safetensors"), load_file(folder / "ema.safetensors")

    _, average = files(1)
    average = {name: value.double() for name, value in average.items()}
    for step in (2, 3, 4):
        weights, ema = files(step)
        u = step - 1  # the update of this step
        decay = min(0.2, (1 + u) / (10 + u))
        average = {n: decay * a + (1 - decay) * weights[n].double() for n, a in average.items()}
        for name, value in ema.items():
            torch.testing.assert_close(value.double(), average[name], rtol=1e-5, atol=1e-6)
    moved = max(float((ema[n] - weights[n]).abs().max()) for n in ema)
    assert moved > 1e-3  # the average trails the weights
