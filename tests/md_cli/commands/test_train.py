"""``md train`` as a user runs it: the files of a run, resume, and one-line errors."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.train.logs import read_metrics
from mdcore.train.run_config import read_config
from tests.mdcore.train.helpers import one_torch_thread, write_dataset

TINY = ["--denoiser", "unet3d", "--preset", "tiny", "--batch", "2", "--device", "cpu"]


@pytest.fixture(scope="module")
def cli():
    return build_cli()


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    with one_torch_thread():
        yield


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), count=3, failed=1)


def invoke(cli, *args):
    return CliRunner().invoke(cli, ["train", *map(str, args)])


def test_train_writes_a_run_and_resumes_it(cli, data, tmp_path):
    run = tmp_path / "run"
    result = invoke(cli, data, "--out", run, *TINY, "--steps", "4", "--checkpoint-every", "2")
    assert result.exit_code == 0, result.output
    assert (
        f"training unet3d (preset tiny) on bcc-8: 3 records, batch 2 over 1 process(es), "
        f"4 steps on cpu -> {run}" in result.output
    )
    assert "step 4: loss" in result.output
    for name in (
        "config.json",
        "model.safetensors",
        "ema.safetensors",
        "train_state.safetensors",
        "train_state.json",
        "metrics.csv",
        "loss.png",
    ):
        assert (run / name).is_file(), name
    assert (run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [row.step for row in read_metrics(run)] == [2, 4]  # --log-every 10, checkpoints

    again = invoke(cli, data, "--out", run, "--resume", "--steps", "6", "--log-every", "1")
    assert again.exit_code == 0, again.output
    assert "resuming at step 4 unet3d (preset tiny)" in again.output
    assert [row.step for row in read_metrics(run)] == [2, 4, 5, 6]
    done = invoke(cli, data, "--out", run, "--resume")
    assert done.exit_code == 0 and "already at step 6; pass a larger --steps" in done.output


def test_help_shows_an_example(cli):
    result = CliRunner().invoke(cli, ["train", "--help"])
    assert result.exit_code == 0
    assert "Example:" in result.output
    assert "md train chair-grids --out chair-run" in result.output
    assert "torchrun --nproc_per_node=4 -m md_cli train" in result.output


def test_python_dash_m_md_cli_runs_md():
    result = subprocess.run(
        [sys.executable, "-m", "md_cli", "train", "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0 and "Usage: md train" in result.stdout


def error_line(result) -> str:
    assert result.exit_code == 1
    (line,) = result.output.strip().splitlines()
    return line


def test_bad_input_is_one_error_line(cli, data, tmp_path):
    missing = tmp_path / "nothing"
    assert error_line(invoke(cli, missing, "--out", tmp_path / "r", *TINY)) == (
        f"Error: {missing}: no such dataset folder; fit meshes into it first (md fit)"
    )
    empty = write_dataset(tmp_path / "empty", count=0, failed=1)
    assert error_line(invoke(cli, empty, "--out", tmp_path / "r", *TINY)) == (
        f"Error: {empty} has no fitted records (manifest.jsonl with status ok); run md fit first"
    )
    run = tmp_path / "run"
    assert invoke(cli, data, "--out", run, *TINY, "--steps", "1").exit_code == 0
    line = error_line(invoke(cli, data, "--out", run, "--denoiser", "gnn", "--steps", "1"))
    assert line == (
        f"Error: {run} holds unet3d (preset tiny) on bcc-8 but gnn (preset tiny) was asked "
        f"for; give another run folder"
    )
    line = error_line(invoke(cli, data, "--out", tmp_path / "new", "--resume"))
    assert line == (
        f"Error: --resume: {tmp_path / 'new'} holds no run (no config.json); start a new one"
    )
    line = error_line(invoke(cli, data, "--out", run, *TINY, "--steps", "1"))
    assert line == (
        f"Error: {run} already holds unet3d (preset tiny) on bcc-8 at step 1; resume it, or "
        f"give another run folder"
    )
    line = error_line(invoke(cli, data, "--out", tmp_path / "other", "--denoiser", "nope"))
    assert line.startswith("Error: unknown denoiser 'nope'; known: gnn, ")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    line = error_line(invoke(cli, data, "--out", tmp_path / "junk", *TINY))
    assert line == (
        f"Error: {tmp_path / 'junk'} exists and is not a training run; give another run folder"
    )


def test_compile_is_announced_and_the_network_goes_through_it(cli, data, tmp_path, monkeypatch):
    """torch.compile takes minutes on the first steps of a big U-Net: md train says so first.
    A stand-in for torch.compile (a real one needs a C++ toolchain) records what it wrapped."""
    import torch

    wrapped = []
    monkeypatch.setattr(torch, "compile", lambda module: wrapped.append(module) or module)
    run = tmp_path / "run"
    result = invoke(cli, data, "--out", run, *TINY, "--steps", "2", "--compile")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[1] == "torch.compile builds the network in the first steps: minutes, not ms"
    assert len(wrapped) == 1 and isinstance(wrapped[0], torch.nn.Module)
    plain = invoke(cli, data, "--out", tmp_path / "plain", *TINY, "--steps", "2")
    assert "torch.compile" not in plain.output


def test_ctrl_c_ends_the_step_writes_a_checkpoint_and_says_how_to_go_on(
    cli, data, tmp_path, monkeypatch
):
    from mdcore.train.step import Trainer

    real_step = Trainer.step

    def step_interrupted_at_1(self, x0, step):
        if step == 1:  # the second step: Ctrl-C lands before its update
            signal.raise_signal(signal.SIGINT)
        return real_step(self, x0, step)

    monkeypatch.setattr(Trainer, "step", step_interrupted_at_1)
    run = tmp_path / "run"
    result = invoke(cli, data, "--out", run, *TINY, "--steps", "4")
    assert result.exit_code == 130, result.output
    assert result.output.splitlines()[-2:] == [
        "md train: stopped after step 2, checkpoint written; --resume continues the run",
        "md: interrupted",
    ]
    assert read_config(run).step == 2
