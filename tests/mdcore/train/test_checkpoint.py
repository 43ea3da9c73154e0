"""Run folders: what they hold, strict loading, files of another run or step refused, damaged
checkpoints passed over, and the flat layout of older runs."""

from __future__ import annotations

import errno
import json
import re
import shutil

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from mdcore.config import ConfigError
from mdcore.errors import MdError
from mdcore.train.checkpoint import CheckpointError, load_checkpoint
from mdcore.train.data import GridDataset
from mdcore.train.run_config import read_run_config
from mdcore.train.run_folder import checkpoint_folder, read_config
from mdcore.train.session import open_run, train
from tests.mdcore.train.helpers import (
    assert_same_files,
    flatten,
    newest,
    rewrite,
    tensors,
    write_dataset,
)

TINY = {"steps": 4, "batch": 2, "warmup": 1, "checkpoint_every": 2, "log_every": 1}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return GridDataset.load(write_dataset(tmp_path_factory.mktemp("data")))


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    """A 4-step tiny U-Net run, checkpointed at steps 2 and 4."""
    root = tmp_path_factory.mktemp("checkpoint")
    seen = []

    def look(step):
        if step == 1:  # config.json comes before any checkpoint
            names = sorted(p.name for p in (root / "run").iterdir())
            seen.append((read_run_config(root / "run").step, names))

    train(data, root / "run", denoiser="unet3d", preset="tiny", options=TINY, on_step=look)
    assert seen == [(0, ["config.json", "metrics.csv"])]
    return root / "run"


def copy_run(run, to):
    return shutil.copytree(run, to)


def test_a_run_folder_holds_its_checkpoints_each_in_a_folder_of_safetensors_and_json(run):
    assert sorted(p.name for p in run.iterdir()) == [
        "checkpoints",
        "config.json",
        "loss.png",
        "metrics.csv",
    ]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step-00000002",
        "step-00000004",
    ]
    folder = checkpoint_folder(run, 4)
    assert sorted(p.name for p in folder.iterdir()) == [
        "config.json",
        "ema.safetensors",
        "manifest.json",
        "model.safetensors",
        "train_state.json",
        "train_state.safetensors",
    ]
    top = json.loads((run / "config.json").read_text())
    assert "step" not in top and re.fullmatch(r"[0-9a-f]{16}", top["run_id"])
    config = json.loads((folder / "config.json").read_text())
    assert config == {**top, "step": 4}
    assert (config["denoiser"], config["preset"], config["grid"], config["resolution"]) == (
        "unet3d",
        "tiny",
        "bcc",
        8,
    )
    assert config["train"]["steps"] == 4 and config["train"]["keep"] == 2 and config["version"]
    state = json.loads((folder / "train_state.json").read_text())
    # 4 records read 2 at a time: 4 steps are 2 epochs
    assert (state["step"], state["epoch"], state["position"], state["ema_updates"]) == (4, 2, 0, 4)
    assert state["run_id"] == top["run_id"]
    optimiser = load_file(str(folder / "train_state.safetensors"))
    assert "state/conv_in.weight/exp_avg" in optimiser
    assert optimiser["state/conv_in.weight/step"].item() == 4
    for name in ("model", "ema", "train_state"):
        with safe_open(str(folder / f"{name}.safetensors"), framework="pt") as f:
            assert f.metadata() == {"step": "4", "run_id": top["run_id"]}


def test_the_manifest_lists_every_file_with_its_size_and_sha256(run):
    import hashlib

    folder = checkpoint_folder(run, 4)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert list(manifest) == ["run_id", "step", "files"]
    assert manifest["run_id"] == read_run_config(run).run_id and manifest["step"] == 4
    listed = {p.name for p in folder.iterdir()} - {"manifest.json"}
    assert set(manifest["files"]) == listed
    for name, entry in manifest["files"].items():
        data = (folder / name).read_bytes()
        assert entry == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def test_load_checkpoint_gives_the_newest_checkpoint_with_the_ema_or_the_raw_weights(run):
    folder = checkpoint_folder(run, 4)
    ema, raw = tensors(folder / "ema.safetensors"), tensors(folder / "model.safetensors")
    averaged = load_checkpoint(run)
    assert averaged.config.describe() == "unet3d (preset tiny) on bcc-8"
    assert averaged.config.step == 4 and read_config(run).step == 4
    assert averaged.grid.key == "bcc-8" and not averaged.model.training
    assert torch.equal(averaged.model.conv_in.weight, ema["conv_in.weight"])
    plain = load_checkpoint(run, ema=False).model
    assert torch.equal(plain.conv_in.weight, raw["conv_in.weight"])
    assert not torch.equal(raw["conv_in.weight"], ema["conv_in.weight"])
    older = load_checkpoint(checkpoint_folder(run, 2))  # a checkpoint folder is a run too
    assert older.config.step == 2
    weights = tensors(checkpoint_folder(run, 2) / "ema.safetensors")["conv_in.weight"]
    assert torch.equal(older.model.conv_in.weight, weights)


def test_tensors_that_do_not_fit_the_network_name_the_first_key_and_both_shapes(run, tmp_path):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    config = json.loads((folder / "config.json").read_text())
    config["model"]["width"] = 16  # the network built from the config is now wider
    rewrite(folder, "config.json", json.dumps(config).encode())
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(edited)
    message = str(error.value)
    assert "ema.safetensors does not fit the network of unet3d (preset tiny) on bcc-8" in message
    assert "embed_time.mlp.0.weight is [32, 8] in the file but [64, 16] here" in message


def test_a_damaged_newest_checkpoint_is_passed_over_with_a_warning(run, tmp_path):
    broken = copy_run(run, tmp_path / "broken")
    (checkpoint_folder(broken, 4) / "ema.safetensors").unlink()
    with pytest.warns(UserWarning) as warned:
        checkpoint = load_checkpoint(broken)
    assert checkpoint.config.step == 2
    assert [str(w.message) for w in warned] == [
        f"{checkpoint_folder(broken, 4)} is damaged (ema.safetensors is missing); loading an "
        f"older checkpoint"
    ]
    (checkpoint_folder(broken, 2) / "model.safetensors").write_bytes(b"cut")
    with pytest.warns(UserWarning), pytest.raises(CheckpointError, match=r"broken has no checkpo"):
        load_checkpoint(broken)


def test_a_file_of_another_run_is_refused_naming_both_ids_and_the_file(data, run, tmp_path):
    other = tmp_path / "other"
    train(data, other, denoiser="unet3d", preset="tiny", options={**TINY, "seed": 1})
    ours, theirs = read_run_config(run).run_id, read_run_config(other).run_id
    assert ours != theirs
    for name in ("model.safetensors", "ema.safetensors"):  # same size, same step
        mixed = copy_run(run, tmp_path / f"mixed-{name}")
        shutil.copy(checkpoint_folder(other, 4) / name, checkpoint_folder(mixed, 4) / name)
        path = checkpoint_folder(mixed, 4) / name
        line = (
            f"{path} belongs to run {theirs} but the run is run {ours}: it was copied in from "
            f"another run; put the run's own file back, or remove {path.parent}"
        )
        with pytest.raises(CheckpointError) as loading:
            load_checkpoint(mixed, ema=name == "ema.safetensors")
        with pytest.raises(CheckpointError) as resuming:
            open_run(data, mixed, resume=True)
        assert str(loading.value) == str(resuming.value) == line


def test_a_swapped_file_of_the_run_itself_fails_its_sha256_on_resume(data, run, tmp_path):
    swapped = copy_run(run, tmp_path / "swapped")
    older, newer = checkpoint_folder(swapped, 2), checkpoint_folder(swapped, 4)
    shutil.copy(older / "model.safetensors", newer / "model.safetensors")  # same size
    with pytest.raises(CheckpointError, match=r"model.safetensors is from step 2 but .* step 4"):
        load_checkpoint(swapped, ema=False)  # loading reads no digests, but the step
    session = open_run(data, swapped, resume=True)
    assert session.plan.start.folder == older
    assert [str(d) for d in session.plan.passed] == [
        f"{newer} is damaged (model.safetensors is not the file its manifest lists (another "
        f"sha256))"
    ]
    assert not newer.exists()  # removed when the run was opened


def test_a_file_without_a_run_id_is_foreign_in_a_checkpoint_folder(run, tmp_path):
    stripped = copy_run(run, tmp_path / "stripped")
    folder = checkpoint_folder(stripped, 4)
    path = folder / "ema.safetensors"
    save_file(tensors(path), str(path), metadata={"step": "4"})  # no run_id
    with pytest.raises(CheckpointError) as caught:
        load_checkpoint(stripped)
    ours = read_run_config(run).run_id
    assert str(caught.value).startswith(
        f"{path} belongs to a run without an id but the run is run {ours}: it was copied in"
    )


def test_an_ema_file_that_does_not_fit_the_network_is_refused_on_resume(data, run, tmp_path):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    with safe_open(str(folder / "ema.safetensors"), framework="pt") as f:
        metadata = f.metadata()
    ema = tensors(folder / "ema.safetensors")
    ema["conv_in.weight"] = torch.zeros(3, *ema["conv_in.weight"].shape[1:])
    save_file(ema, str(tmp_path / "ema"), metadata=metadata)
    rewrite(folder, "ema.safetensors", (tmp_path / "ema").read_bytes())  # its digest listed
    with pytest.raises(CheckpointError) as caught:
        open_run(data, edited, resume=True)
    assert str(caught.value).startswith(
        f"{folder / 'ema.safetensors'} does not fit the network of unet3d (preset tiny) on bcc-8"
    )
    assert "conv_in.weight" in str(caught.value)


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda state: {"step": 20}, "missing epoch, position, seconds, ema_updates, param_gro"),
        (lambda state: [], "the training state must be an object with keys step, epoch, "),
        (lambda state: {**state, "step": "4"}, 'step is "4", expected an integer'),
        (lambda state: {**state, "lr": 1}, "unknown training state key(s) lr; known: step, "),
    ],
    ids=["step-only", "list", "wrong-type", "unknown-key"],
)
def test_a_train_state_json_of_the_wrong_shape_is_one_line_naming_it(
    data, run, tmp_path, edit, problem
):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    state = json.loads((folder / "train_state.json").read_text())
    rewrite(folder, "train_state.json", json.dumps(edit(state)).encode())
    with pytest.raises(ConfigError) as error:
        open_run(data, edited, resume=True)
    assert str(error.value).startswith(f"{folder / 'train_state.json'}: {problem}")
    assert "\n" not in str(error.value)


def _edited_optimizer_state(run, to, edit):
    """A copy of ``run`` whose newest train_state.safetensors went through ``edit``."""
    edited = copy_run(run, to)
    folder = checkpoint_folder(edited, 4)
    path = folder / "train_state.safetensors"
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    state = tensors(path)
    edit(state)
    save_file(state, str(to.parent / "state"), metadata=metadata)
    rewrite(folder, path.name, (to.parent / "state").read_bytes())
    return edited, path


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda s: s.update({"state/conv_in.weight": torch.zeros(1)}),
         "holds state/conv_in.weight, which is no optimiser state"),
        (lambda s: s.update({"adam/conv_in.weight/exp_avg": torch.zeros(1)}),
         "holds adam/conv_in.weight/exp_avg, which is no optimiser state"),
        (lambda s: s.update({"state/gone.weight/exp_avg": torch.zeros(1)}),
         "holds state for gone.weight, which the model lacks"),
        (lambda s: s.update({"state/conv_in.bias/exp_avg": torch.zeros(3)}),
         "does not match the model: state/conv_in.bias/exp_avg is [3] but conv_in.bias is [8]"),
    ],
    ids=["two-parts", "wrong-head", "unknown-parameter", "short-bias"],
)  # fmt: skip
def test_optimiser_state_that_does_not_fit_the_model_is_named(data, run, tmp_path, edit, problem):
    edited, path = _edited_optimizer_state(run, tmp_path / "edited", edit)
    with pytest.raises(CheckpointError) as caught:
        open_run(data, edited, resume=True)
    assert str(caught.value) == f"{path} {problem}"


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda c: c.update(denoiser="nope"), "names denoiser 'nope', which no installed plugin"),
        (lambda c: c.update(grid="nope"), "names grid 'nope', which no installed plugin"),
        (lambda c: c["model"].update(depth=3), "depth"),
    ],
    ids=["denoiser", "grid", "model-key"],
)
def test_a_config_json_naming_what_cannot_be_built_is_named(run, tmp_path, edit, problem):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    rewrite(folder, "config.json", json.dumps(config).encode())
    with pytest.raises(MdError) as caught:
        load_checkpoint(edited)
    assert str(caught.value).startswith(str(folder / "config.json"))
    assert problem in str(caught.value)


def test_a_weights_file_that_does_not_parse_is_named(run, tmp_path):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    rewrite(folder, "ema.safetensors", b"\x08\x00\x00\x00\x00\x00\x00\x00{bad json")
    with pytest.raises(CheckpointError) as caught:
        load_checkpoint(edited)
    assert str(caught.value).startswith(
        f"{folder / 'ema.safetensors'}: not a readable checkpoint file (Error while deserializing"
    )


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda groups: groups[0]["params"].append("gone.weight"),
         "names parameter 'gone.weight', which the model lacks"),
        (lambda groups: groups[0]["params"].pop(), "does not fit the optimiser: "),
    ],
    ids=["unknown-parameter", "one-parameter-short"],
)  # fmt: skip
def test_param_groups_that_do_not_fit_the_model_are_named(data, run, tmp_path, edit, problem):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    state = json.loads((folder / "train_state.json").read_text())
    edit(state["param_groups"])
    rewrite(folder, "train_state.json", json.dumps(state).encode())
    with pytest.raises(CheckpointError) as caught:
        open_run(data, edited, resume=True)
    assert problem in str(caught.value)
    assert str(caught.value).startswith(str(folder / "train_state"))


def test_a_family_run_loads_with_its_label_embedding(tiny_family_run, tmp_path):
    checkpoint = load_checkpoint(tiny_family_run)
    assert checkpoint.config.families == ("ball", "blob")
    assert checkpoint.model.config.num_classes == 2
    edited = copy_run(tiny_family_run, tmp_path / "edited")
    folder = newest(edited)
    config = json.loads((folder / "config.json").read_text())
    config["model"]["num_classes"] = 3
    rewrite(folder, "config.json", json.dumps(config).encode())
    with pytest.raises(MdError, match=r"config.json names 2 families but its model config has n"):
        load_checkpoint(edited)


def test_a_failed_write_is_an_os_error_with_the_code_safetensors_gave(monkeypatch, run, tmp_path):
    from safetensors import SafetensorError

    from mdcore.train import checkpoint

    config = read_run_config(run)
    for text, code in (("I/O error: No space left on device (os error 28)", 28),
                       ("something else", errno.EIO)):  # fmt: skip

        def fail(*args, text=text, **kwargs):
            raise SafetensorError(text)

        monkeypatch.setattr(checkpoint, "save_file", fail)
        with pytest.raises(OSError) as caught:
            checkpoint._tensor_file({"w": torch.ones(2)}, config)(tmp_path / "w.safetensors")
        assert caught.value.errno == code
        assert caught.value.strerror == f"SafetensorError: {text}"


def test_a_manifest_that_does_not_parse_makes_its_checkpoint_damaged(run, tmp_path):
    edited = copy_run(run, tmp_path / "edited")
    folder = checkpoint_folder(edited, 4)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"]["model.safetensors"]["size"] = "big"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.warns(UserWarning) as warned:
        assert read_config(edited).step == 2
    assert str(warned[0].message) == (
        f"{folder} is damaged ({folder / 'manifest.json'}: files.model.safetensors="
        f'{manifest["files"]["model.safetensors"]!r}: must be {{"size": bytes, "sha256": 64 '
        f"hex digits}}); loading an older checkpoint"
    )


def test_a_run_path_that_is_no_run_folder_says_what_it_is(tmp_path):
    (tmp_path / "model.onnx").write_bytes(b"")
    with pytest.raises(MdError, match=r"model.onnx is a file: give a training run folder \(md "):
        load_checkpoint(tmp_path / "model.onnx")
    with pytest.raises(MdError, match=r"gone does not exist: give a training run"):
        load_checkpoint(tmp_path / "gone")
    with pytest.raises(MdError, match=r"config.json is missing: .* is not a training run"):
        load_checkpoint(tmp_path)


def test_a_run_that_stopped_before_its_first_checkpoint_has_none(run, tmp_path):
    young = tmp_path / "young"
    young.mkdir()
    shutil.copy(run / "config.json", young / "config.json")
    with pytest.raises(CheckpointError, match=r"young has no checkpoint yet"):
        load_checkpoint(young)


# the flat layout of runs written before checkpoints/ -------------------------------------


def test_a_flat_run_loads_as_before(run, tmp_path):
    flat = flatten(run, tmp_path / "flat")
    checkpoint = load_checkpoint(flat)
    assert checkpoint.config.step == 4 and checkpoint.config.run_id == ""
    ema = tensors(flat / "ema.safetensors")
    assert all(torch.equal(v, ema[k]) for k, v in checkpoint.model.state_dict().items())
    (flat / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"model.safetensors is missing"):
        load_checkpoint(flat, ema=False)


def test_a_flat_run_given_an_id_loads_its_files_without_one_and_refuses_another_runs(run, tmp_path):
    """A flat run that a resume gave an id (config.json) before its first new checkpoint:
    its old files carry no id and still load; a file with another run's id does not."""
    flat = flatten(run, tmp_path / "flat")
    config = json.loads((flat / "config.json").read_text())
    (flat / "config.json").write_text(json.dumps({**config, "run_id": "0123456789abcdef"}))
    assert load_checkpoint(flat).config.step == 4
    path = flat / "ema.safetensors"
    save_file(tensors(path), str(path), metadata={"step": "4", "run_id": "fedcba9876543210"})
    with pytest.raises(CheckpointError, match=r"belongs to run fedcba9876543210 but the run is"):
        load_checkpoint(flat)


def test_flat_files_of_different_steps_are_refused(run, tmp_path):
    mixed = flatten(run, tmp_path / "mixed")
    save_file(tensors(mixed / "model.safetensors"), str(mixed / "model.safetensors"),
              metadata={"step": "2"})  # fmt: skip
    with pytest.raises(CheckpointError, match=r"model.safetensors is from step 2 but .* step 4"):
        load_checkpoint(mixed, ema=False)


def test_a_flat_run_resumes_exactly_into_checkpoints(data, run, tmp_path):
    whole = tmp_path / "whole"
    train(data, whole, denoiser="unet3d", preset="tiny", options={**TINY, "steps": 6})
    flat = flatten(run, tmp_path / "flat")
    before = {p.name: p.read_bytes() for p in flat.iterdir() if p.suffix == ".safetensors"}
    session = open_run(data, flat, resume=True, options={"steps": 6})
    assert session.plan.start.folder == flat and session.config.step == 4
    session.train()
    assert sorted(p.name for p in (flat / "checkpoints").iterdir()) == ["step-00000006"]
    assert_same_files(checkpoint_folder(whole, 6), checkpoint_folder(flat, 6))
    # the old checkpoint stays as it was, and the run got an id its new files carry
    assert before == {p.name: p.read_bytes() for p in flat.iterdir() if p.suffix == ".safetensors"}
    top = read_run_config(flat)
    assert top.step == 4 and re.fullmatch(r"[0-9a-f]{16}", top.run_id)
    assert read_config(flat).run_id == top.run_id and newest(flat).name == "step-00000006"
