"""Run folders: what they hold, strict loading, and errors that name what does not match."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from mdcore.errors import MdError
from mdcore.train.checkpoint import CheckpointError, load_checkpoint
from mdcore.train.data import GridDataset
from mdcore.train.run_config import read_config
from mdcore.train.session import train
from tests.mdcore.train.helpers import write_dataset

TINY = {"steps": 4, "batch": 2, "warmup": 1, "checkpoint_every": 2, "log_every": 1}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 4-step tiny U-Net run, checkpointed at steps 2 and 4."""
    root = tmp_path_factory.mktemp("checkpoint")
    data = GridDataset.load(write_dataset(root / "data"))
    seen = []

    def look(step):
        if step == 1:  # config.json comes before any checkpoint
            seen.append(
                (read_config(root / "run").step, (root / "run" / "model.safetensors").exists())
            )

    train(data, root / "run", denoiser="unet3d", preset="tiny", options=TINY, on_step=look)
    assert seen == [(0, False)]
    return root / "run"


def test_a_run_folder_holds_safetensors_and_json_only(run):
    assert sorted(p.name for p in run.iterdir()) == [
        "config.json",
        "ema.safetensors",
        "loss.png",
        "metrics.csv",
        "model.safetensors",
        "train_state.json",
        "train_state.safetensors",
    ]
    config = json.loads((run / "config.json").read_text())
    assert (config["denoiser"], config["preset"], config["grid"], config["resolution"]) == (
        "unet3d",
        "tiny",
        "bcc",
        8,
    )
    assert config["step"] == 4 and config["train"]["steps"] == 4 and config["version"]
    assert config["schedule"] == {
        "kind": "linear",
        "num_timesteps": 1000,
        "beta_start": 1e-4,
        "beta_end": 0.02,
    }
    state = json.loads((run / "train_state.json").read_text())
    # 4 records read 2 at a time: 4 steps are 2 epochs
    assert (state["step"], state["epoch"], state["position"], state["ema_updates"]) == (4, 2, 0, 4)
    optimiser = load_file(str(run / "train_state.safetensors"))
    assert "state/conv_in.weight/exp_avg" in optimiser
    assert optimiser["state/conv_in.weight/step"].item() == 4


def test_load_checkpoint_gives_the_ema_or_the_raw_weights(run):
    ema = load_file(str(run / "ema.safetensors"))
    raw = load_file(str(run / "model.safetensors"))
    averaged = load_checkpoint(run)
    assert averaged.config.describe() == "unet3d (preset tiny) on bcc-8"
    assert averaged.grid.key == "bcc-8" and not averaged.model.training
    assert torch.equal(averaged.model.conv_in.weight, ema["conv_in.weight"])
    plain = load_checkpoint(run, ema=False).model
    assert torch.equal(plain.conv_in.weight, raw["conv_in.weight"])
    assert not torch.equal(raw["conv_in.weight"], ema["conv_in.weight"])


def copy_run(run, to):
    to.mkdir()
    for path in run.iterdir():
        (to / path.name).write_bytes(path.read_bytes())
    return to


def test_tensors_that_do_not_fit_the_network_name_the_first_key_and_both_shapes(run, tmp_path):
    edited = copy_run(run, tmp_path / "edited")
    config = json.loads((edited / "config.json").read_text())
    config["model"]["width"] = 16  # the network built from the config is now wider
    (edited / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(edited)
    message = str(error.value)
    assert "ema.safetensors does not fit the network of unet3d (preset tiny) on bcc-8" in message
    assert "embed_time.mlp.0.weight is [32, 8] in the file but [64, 16] here" in message


def test_a_missing_file_is_named(run, tmp_path):
    broken = copy_run(run, tmp_path / "broken")
    (broken / "ema.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"ema.safetensors is missing"):
        load_checkpoint(broken)
    with pytest.raises(MdError, match=r"config.json is missing: .* is not a training run"):
        load_checkpoint(tmp_path)


def test_a_run_path_that_is_no_run_folder_says_what_it_is(tmp_path):
    (tmp_path / "model.onnx").write_bytes(b"")
    with pytest.raises(MdError, match=r"model.onnx is a file: give a training run folder \(md "):
        load_checkpoint(tmp_path / "model.onnx")
    with pytest.raises(MdError, match=r"gone does not exist: give a training run"):
        load_checkpoint(tmp_path / "gone")


def test_a_run_that_stopped_before_its_first_checkpoint_has_none(run, tmp_path):
    young = copy_run(run, tmp_path / "young")
    config = json.loads((young / "config.json").read_text())
    (young / "config.json").write_text(json.dumps({**config, "step": 0}))
    with pytest.raises(CheckpointError, match=r"young has no checkpoint yet"):
        load_checkpoint(young)


def test_files_of_different_steps_are_refused(run, tmp_path):
    mixed = copy_run(run, tmp_path / "mixed")
    tensors = load_file(str(mixed / "model.safetensors"))
    save_file(tensors, str(mixed / "model.safetensors"), metadata={"step": "2"})
    with pytest.raises(CheckpointError, match=r"model.safetensors is from step 2 but .* step 4"):
        load_checkpoint(mixed, ema=False)
