"""``md train`` as a user runs it: the files of a run, resume, and one-line errors."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from safetensors import SafetensorError

from md_cli.main import build_cli
from mdcore.folder_lock import hold
from mdcore.torch_threads import one_torch_thread
from mdcore.train.checkpoint import load_checkpoint
from mdcore.train.logs import read_metrics
from mdcore.train.run_folder import checkpoint_folder, read_config
from tests.mdcore.train.helpers import flatten, write_dataset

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
    assert f"training; checkpoint in {checkpoint_folder(run, 4)}\n" in result.output
    assert sorted(p.name for p in run.iterdir()) == [
        ".md-writer.lock",
        "checkpoints",
        "config.json",
        "loss.png",
        "metrics.csv",
    ]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step-00000002",
        "step-00000004",
    ]
    assert (run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [row.step for row in read_metrics(run)] == [2, 4]  # --log-every 10, checkpoints

    again = invoke(cli, data, "--out", run, "--resume", "--steps", "6", "--log-every", "1")
    assert again.exit_code == 0, again.output
    assert again.output.splitlines()[:2] == [
        f"resuming from {checkpoint_folder(run, 4)} (step 4)",
        f"training unet3d (preset tiny) on bcc-8: 3 records, batch 2 over 1 process(es), 6 "
        f"steps on cpu -> {run}",
    ]
    assert [row.step for row in read_metrics(run)] == [2, 4, 5, 6]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step-00000004",
        "step-00000006",
    ]  # --keep 2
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


def stopped_line(result) -> str:
    """The one error line that ends a run that had started training."""
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.output.strip().splitlines()
    assert lines[0].startswith("training ") and lines[-1].startswith("Error: ")
    return lines[-1]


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

    def step_interrupted_at_1(self, x0, step, labels=None):
        if step == 1:  # the second step: Ctrl-C lands before its update
            signal.raise_signal(signal.SIGINT)
        return real_step(self, x0, step, labels)

    monkeypatch.setattr(Trainer, "step", step_interrupted_at_1)
    run = tmp_path / "run"
    result = invoke(cli, data, "--out", run, *TINY, "--steps", "4")
    assert result.exit_code == 130, result.output
    assert result.output.splitlines()[-2:] == [
        "md train: stopped after step 2, checkpoint written; --resume continues the run",
        "md: interrupted",
    ]
    assert read_config(run).step == 2


# one writer, a full disk, damaged and old run folders ----------------------------------------


def test_a_second_md_train_into_the_same_run_is_refused_naming_the_first(cli, data, tmp_path):
    run = tmp_path / "run"
    with hold(run, "md train"):  # what the first md train holds while it trains
        line = error_line(invoke(cli, data, "--out", run, *TINY, "--steps", "2"))
    assert line == (
        f"Error: {run} is being written by another md (pid {os.getpid()}, md train); wait for "
        f"it to end, or give another folder"
    )
    assert [p.name for p in run.iterdir()] == [".md-writer.lock"]
    assert invoke(cli, data, "--out", run, *TINY, "--steps", "2").exit_code == 0  # a new run


FULL = "Error while serializing: I/O error: No space left on device (os error 28)"


@pytest.mark.parametrize(
    "where, argument, error, failing",
    [
        # what safetensors raises on a real ENOSPC
        ("mdcore.train.checkpoint.save_file", 1, SafetensorError(FULL), "ema.safetensors"),
        ("mdcore.train.commit._write_new", 0, OSError(errno.ENOSPC, "no space"), "manifest.json"),
        ("os.mkdir", 0, OSError(errno.EROFS, "read-only"), ""),
    ],
    ids=["safetensors", "json", "read-only"],
)
def test_a_full_disk_is_one_line_and_leaves_the_last_checkpoint_whole(
    cli, data, tmp_path, monkeypatch, where, argument, error, failing
):
    """The write of step 4's checkpoint fails at ``failing`` (its folder: "")."""
    module, name = where.rsplit(".", 1)
    real = getattr(__import__(module, fromlist=[name]), name)

    def fails(*args, **kwargs):
        path = Path(args[argument])
        folder = path.parent if failing else path
        if folder.name.startswith(".step-00000004.") and path.name == (failing or path.name):
            raise error
        return real(*args, **kwargs)

    monkeypatch.setattr(where, fails)
    run = tmp_path / "run"
    line = stopped_line(
        invoke(cli, data, "--out", run, *TINY, "--steps", "6", "--checkpoint-every", "2")
    )
    fix = {
        errno.ENOSPC: "the disk is full; free some space and rerun",
        errno.EROFS: "the file system is read-only; choose another folder",
    }[errno.ENOSPC if isinstance(error, SafetensorError) else error.errno]
    target = checkpoint_folder(run, 4) / failing if failing else checkpoint_folder(run, 4)
    assert line == (
        f"Error: cannot write {target}: {fix}; the last good checkpoint (step 2) is intact in {run}"
    )
    monkeypatch.undo()
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-00000002"]
    assert load_checkpoint(run).config.step == 2
    resumed = invoke(cli, data, "--out", run, "--resume")
    assert resumed.exit_code == 0 and f"resuming from {checkpoint_folder(run, 2)}" in resumed.output


def test_resume_passes_over_a_damaged_checkpoint_saying_so_and_cleans_up(cli, data, tmp_path):
    run = tmp_path / "run"
    assert (
        invoke(cli, data, "--out", run, *TINY, "--steps", "4", "--checkpoint-every", "2").exit_code
        == 0
    )
    damaged = checkpoint_folder(run, 4)
    listed = json.loads((damaged / "manifest.json").read_text())["files"]["model.safetensors"]
    (damaged / "model.safetensors").write_bytes(b"\0" * 10)
    killed = [
        run / ".loss.png.0123456789abcdef.tmp",  # a temp file of a killed write
        run / "checkpoints" / ".step-00000006.fedcba9876543210.tmp",  # a checkpoint's
    ]
    killed[0].write_bytes(b"half")
    killed[1].mkdir()
    (killed[1] / "model.safetensors").write_bytes(b"half")
    result = invoke(cli, data, "--out", run, "--resume")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[:2] == [
        f"md train: {damaged} is damaged (model.safetensors has 10 bytes, its manifest says "
        f"{listed['size']}); removed",
        f"resuming from {checkpoint_folder(run, 2)} (step 2)",
    ]
    assert not any(path.exists() for path in killed)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step-00000002",
        "step-00000004",
    ]


def test_keep_sets_how_many_checkpoints_stay(cli, data, tmp_path):
    run = tmp_path / "run"
    args = ("--steps", "6", "--checkpoint-every", "2", "--keep", "1")
    assert invoke(cli, data, "--out", run, *TINY, *args).exit_code == 0
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["step-00000006"]
    assert json.loads((run / "config.json").read_text())["train"]["keep"] == 1


@pytest.mark.parametrize(
    "text, problem",
    [('{"step": 20}', "missing epoch, position, "), ("[]", "must be an object with keys step, ")],
)
def test_a_train_state_json_of_the_wrong_shape_in_an_old_run_is_one_line(
    cli, data, tmp_path, text, problem
):
    run = tmp_path / "run"
    args = ("--steps", "20", "--checkpoint-every", "20")
    assert invoke(cli, data, "--out", run, *TINY, *args).exit_code == 0
    old = flatten(run, tmp_path / "old")  # the layout the probe found a traceback in
    (old / "train_state.json").write_text(text)
    line = error_line(invoke(cli, data, "--out", old, "--resume", "--steps", "21"))
    assert line.startswith(f"Error: {old / 'train_state.json'}: ") and problem in line


def test_an_old_run_resumes_and_its_next_checkpoint_goes_into_checkpoints(cli, data, tmp_path):
    run = tmp_path / "run"
    assert invoke(cli, data, "--out", run, *TINY, "--steps", "2").exit_code == 0
    old = flatten(run, tmp_path / "old")
    before = {p.name: p.read_bytes() for p in old.glob("*.safetensors")}
    result = invoke(cli, data, "--out", old, "--resume", "--steps", "3")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[0] == f"resuming from {old} (step 2)"
    assert [p.name for p in (old / "checkpoints").iterdir()] == ["step-00000003"]
    assert before == {p.name: p.read_bytes() for p in old.glob("*.safetensors")}
    top = json.loads((old / "config.json").read_text())  # the old checkpoint's step stays
    assert top["step"] == 2 and top["train"]["steps"] == 3 and len(top["run_id"]) == 16
    assert read_config(old).run_id == top["run_id"] and load_checkpoint(old).config.step == 3


def test_several_folders_train_one_model_of_their_families(cli, tmp_path):
    folders = [write_dataset(tmp_path / name, count=2, seed=i) for i, name in enumerate("ab")]
    run = tmp_path / "run"
    result = invoke(cli, *folders, "--out", run, *TINY, "--steps", "2", "--label-dropout", "0.5")
    assert result.exit_code == 0, result.output
    assert "families: a, b (labels 0 to 1)" in result.output
    config = read_config(run)
    assert config.families == ("a", "b") and config.model["num_classes"] == 2
    assert config.train["label_dropout"] == 0.5
    assert config.data["families"] == {"a": 2, "b": 2}
    model = load_checkpoint(run, "cpu").model
    assert model.embed_label.table.weight.shape[0] == 3  # two families and "no family"
    again = invoke(cli, folders[0], "--out", run, "--resume", "--steps", "4")
    assert again.exit_code != 0 and "was trained on a, b" in again.output
