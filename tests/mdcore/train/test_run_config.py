"""A run's config.json: written in field order, read back strictly, one line per problem."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest

from mdcore.config import ConfigError
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.train.config import TrainConfig
from mdcore.train.run_config import RunConfig, read_run_config, write_config


def a_config(**changes) -> RunConfig:
    config = RunConfig(
        denoiser="gnn",
        preset="tiny",
        model={"width": 8},
        grid="bcc",
        resolution=8,
        deform_scale=1.0,
        schedule=NoiseSchedule().to_dict(),
        train=TrainConfig(steps=4).to_dict(),
        data={"folder": "grids", "records": 3},
        version="0.1",
        run_id="0123456789abcdef",
        step=2,
    )
    return dataclasses.replace(config, **changes)


def written(tmp_path, edit) -> str:
    """``tmp_path``'s config.json after ``edit`` of its JSON object; returns its path."""
    write_config(tmp_path, a_config())
    path = tmp_path / "config.json"
    values = json.loads(path.read_text())
    edit(values)
    path.write_text(json.dumps(values))
    return re.escape(str(path))


def test_it_round_trips_in_field_order(tmp_path):
    write_config(tmp_path, a_config())
    assert read_run_config(tmp_path) == a_config()
    keys = list(json.loads((tmp_path / "config.json").read_text()))
    assert keys == [f.name for f in dataclasses.fields(RunConfig)][:-1]  # no families
    families = dataclasses.replace(a_config(), families=("chair", "table"))
    write_config(tmp_path, families)
    assert read_run_config(tmp_path) == families
    assert list(json.loads((tmp_path / "config.json").read_text())) == [
        f.name for f in dataclasses.fields(RunConfig)
    ]


def test_the_top_of_a_run_folder_holds_no_step_and_old_files_no_run_id(tmp_path):
    write_config(tmp_path, a_config(step=0))
    assert "step" not in json.loads((tmp_path / "config.json").read_text())
    assert read_run_config(tmp_path).step == 0
    written(tmp_path, lambda v: v.pop("run_id"))
    assert read_run_config(tmp_path).run_id == ""
    assert a_config().describe() == "gnn (preset tiny) on bcc-8"
    assert a_config().at_step(5).step == 5 and a_config().noise_schedule() == NoiseSchedule()


def test_a_value_of_the_wrong_type_names_the_file_and_the_key(tmp_path):
    where = written(tmp_path, lambda v: v.update(step="abc"))
    with pytest.raises(ConfigError, match=rf'^{where}: step is "abc", expected an integer$'):
        read_run_config(tmp_path)
    where = written(tmp_path, lambda v: v.update(train=[1]))
    with pytest.raises(ConfigError, match=rf"^{where}: train is \[1\], expected an object$"):
        read_run_config(tmp_path)


def test_an_unknown_key_names_the_file_and_the_key(tmp_path):
    where = written(tmp_path, lambda v: v.update(stpe=3))
    with pytest.raises(ConfigError, match=rf"^{where}: unknown run config key\(s\) stpe; known: "):
        read_run_config(tmp_path)


def test_missing_keys_are_named_and_step_may_be_missing(tmp_path):
    where = written(tmp_path, lambda v: [v.pop("grid"), v.pop("version")])
    with pytest.raises(
        ConfigError,
        match=rf"^{where}: missing grid, version; the run config holds denoiser, preset, ",
    ):
        read_run_config(tmp_path)
    written(tmp_path, lambda v: v.pop("step"))
    assert read_run_config(tmp_path).step == 0


def test_a_file_that_is_no_json_object_is_refused(tmp_path):
    (tmp_path / "config.json").write_text("[1]")
    with pytest.raises(ConfigError, match=r"config.json: the run config must be an object with"):
        read_run_config(tmp_path)
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(ConfigError, match=r"config.json: not JSON"):
        read_run_config(tmp_path)


def test_a_folder_without_config_json_is_no_run(tmp_path):
    with pytest.raises(MdError) as error:
        read_run_config(tmp_path)
    assert str(error.value) == (
        f"{tmp_path / 'config.json'} is missing: {tmp_path} is not a training run folder (md "
        f"train writes one)"
    )
