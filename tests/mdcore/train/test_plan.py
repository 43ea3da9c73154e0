"""Planning a run: a new run's config, a resumed run's, and the folders and requests refused."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest

import mdcore
from mdcore.errors import FieldError, MdError
from mdcore.folder_lock import LOCK_NAME, hold
from mdcore.train.data import GridDataset
from mdcore.train.plan import plan_run
from mdcore.train.run_config import write_config
from tests.mdcore.train.helpers import write_dataset


def held(data, run, step=1, **kwargs):
    """``run`` holding the gnn's tiny run at ``step``: config.json alone, the flat layout of
    runs before checkpoints/ (planning reads no weights of it)."""
    config = plan_run(data, run, denoiser="gnn", preset="tiny", **kwargs).config.at_step(step)
    run.mkdir()
    write_config(run, config)
    return config


def test_a_new_run_takes_the_named_denoiser_its_preset_and_the_records_grid(data, tmp_path):
    plan = plan_run(data, tmp_path / "run", denoiser="unet3d", options={"batch": 2})
    config = plan.config
    assert plan.own == config and plan.start is None and plan.passed == ()
    assert re.fullmatch(r"[0-9a-f]{16}", config.run_id)
    unet = mdcore.get("denoiser", "unet3d").config_class
    assert (config.denoiser, config.preset) == ("unet3d", unet.DEFAULT_PRESET)
    assert config.model == unet.preset(unet.DEFAULT_PRESET).to_dict()
    assert (config.grid, config.resolution, config.deform_scale) == ("bcc", 8, 1.0)
    assert config.train["batch"] == 2 and config.train["lr"] == 2e-4 and config.step == 0
    assert config.data == {"folder": str(data.folder), "records": 4}
    assert config.version == mdcore.__version__
    assert not (tmp_path / "run").exists()  # planning writes nothing


def test_a_new_run_needs_a_denoiser_name(data, tmp_path):
    with pytest.raises(FieldError) as error:
        plan_run(data, tmp_path / "run")
    assert error.value.field == "denoiser" and error.value.value is None
    assert "a new run needs the name of a registered denoiser" in str(error.value)


def test_an_unknown_denoiser_is_named_with_the_known_ones(data, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(MdError, match=rf"the new run in {re.escape(str(run))} names denoiser "):
        plan_run(data, run, denoiser="nope")
    with pytest.raises(MdError, match=r"'nope', which no installed plugin provides \(known: .*gnn"):
        plan_run(data, run, denoiser="nope")


def test_resuming_keeps_the_runs_values_and_sets_the_options_given(data, tmp_path):
    run = tmp_path / "run"
    before = held(data, run, options={"batch": 2, "lr": 1e-3, "steps": 4})
    plan = plan_run(data, run, resume=True, options={"steps": 9})
    after = plan.config
    assert plan.start.folder == run and plan.start.step == 1 and plan.own == after
    assert after.train == {**before.train, "steps": 9} and after.run_id == before.run_id
    assert (after.denoiser, after.preset, after.model, after.step) == (
        "gnn",
        "tiny",
        before.model,
        1,
    )


def test_a_bad_option_is_a_field_error_and_a_bad_file_value_names_the_file(data, tmp_path):
    run = tmp_path / "run"
    held(data, run)
    with pytest.raises(FieldError, match=r"^batch=0: must be at least 1$"):
        plan_run(data, run, resume=True, options={"batch": 0})
    config = json.loads((run / "config.json").read_text())
    config["train"]["lr"] = -1.0
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(MdError, match=rf"^{re.escape(str(run / 'config.json'))}: lr=-1.0: must be"):
        plan_run(data, run, resume=True)


def test_records_of_another_grid_than_the_run_are_refused_naming_both(data, tmp_path):
    held(data, tmp_path / "run")
    other = GridDataset.load(write_dataset(tmp_path / "d16", count=2, resolution=16))
    with pytest.raises(MdError, match=r"records in .*d16 are bcc-16 but the run is bcc-8"):
        plan_run(other, tmp_path / "run", resume=True)


def test_resume_with_another_denoiser_or_preset_names_both(data, tmp_path):
    run = tmp_path / "run"
    held(data, run)
    with pytest.raises(MdError, match=r"holds gnn \(preset tiny\) on bcc-8 but unet3d \(preset"):
        plan_run(data, run, resume=True, denoiser="unet3d")
    with pytest.raises(
        MdError, match=r"holds gnn \(preset tiny\) .* but gnn \(preset small\) .*; resume it with "
    ):
        plan_run(data, run, resume=True, preset="small")
    with pytest.raises(MdError, match=r"already holds gnn \(preset tiny\) on bcc-8 at step 1; "):
        plan_run(data, run, denoiser="gnn", preset="tiny")
    with pytest.raises(MdError, match=r"holds gnn .* but unet3d .*; give another run folder$"):
        plan_run(data, run, denoiser="unet3d")


def test_a_run_stopped_before_its_first_checkpoint_starts_again(data, tmp_path):
    run = tmp_path / "run"
    held(data, run, step=0, options={"steps": 3})
    config = plan_run(data, run, denoiser="gnn", preset="tiny", options={"steps": 5}).config
    assert config.step == 0 and config.train["steps"] == 5


def test_resume_without_a_run_is_a_field_error(data, tmp_path):
    with pytest.raises(FieldError) as error:
        plan_run(data, tmp_path / "new", resume=True)
    assert (error.value.field, error.value.value) == ("resume", True)
    assert (
        error.value.problem == f"{tmp_path / 'new'} holds no run (no config.json); start a new one"
    )


def test_a_folder_of_other_files_is_refused(data, tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(MdError) as error:
        plan_run(data, tmp_path / "junk", denoiser="gnn")
    assert str(error.value) == (
        f"{tmp_path / 'junk'} exists and is not a training run; give another run folder"
    )


def test_a_run_without_an_id_gets_one_when_it_is_resumed(data, tmp_path):
    run = tmp_path / "run"
    old = held(data, run)
    write_config(run, dataclasses.replace(old, run_id=""))  # as md wrote runs before ids
    plan = plan_run(data, run, resume=True)
    assert re.fullmatch(r"[0-9a-f]{16}", plan.config.run_id) and plan.own.step == 1
    assert plan.start.config.run_id == ""  # its checkpoint's files carry none


def test_the_writer_lock_and_temp_files_of_a_killed_run_leave_a_folder_new(data, tmp_path):
    run = tmp_path / "run"
    with hold(run, "md train"):
        (run / ".config.json.0123456789abcdef.tmp").write_text("{")
        config = plan_run(data, run, denoiser="gnn", preset="tiny").config
    assert config.step == 0 and sorted(p.name for p in run.iterdir()) == [
        ".config.json.0123456789abcdef.tmp",
        LOCK_NAME,
    ]


def test_a_run_of_families_records_them_and_resuming_needs_the_same(tmp_path):
    folders = [write_dataset(tmp_path / name) for name in ("chair", "table")]
    families = GridDataset.load_families(folders)
    config = held(families, tmp_path / "run")
    assert config.families == ("chair", "table") and config.model["num_classes"] == 2
    assert json.loads(config.file_text())["families"] == ["chair", "table"]
    for other in (GridDataset.load_families(folders[::-1]), GridDataset.load(folders[0])):
        with pytest.raises(MdError, match="was trained on chair, table but the data"):
            plan_run(other, tmp_path / "run", resume=True)
    plan = plan_run(families, tmp_path / "run", resume=True)
    assert plan.config.families == ("chair", "table")


def test_a_run_without_families_writes_none_into_its_config(data, tmp_path):
    config = held(data, tmp_path / "run")
    assert config.families == () and config.model["num_classes"] == 0
    assert "families" not in json.loads(config.file_text())
