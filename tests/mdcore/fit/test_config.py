"""FitConfig (mdcore.fit.config): the strict round trip of a record's fit_config, the
presets, and errors a library caller reads (the field, never a flag of md)."""

from __future__ import annotations

import dataclasses
import json

import pytest

from mdcore.config import ConfigError
from mdcore.errors import FieldError
from mdcore.fit.config import PRESETS, FitConfig, fit_config, parse_settings


def test_a_fit_config_round_trips_as_the_record_metadata_holds_it():
    config = fit_config("paper", iters=100, sdf_reg=(0.1, 0.005), offsets_in_pass1=True)
    values = config.to_dict()
    assert list(values) == [f.name for f in dataclasses.fields(FitConfig)]
    assert values["sdf_reg"] == [0.1, 0.005] and values["init"] == "random"
    assert (values["iters_sdf"], values["iters_offsets"]) == (50, 50)
    # what a record's metadata held before FitConfig was a StrictConfig: the same JSON
    assert json.dumps(values, sort_keys=True) == json.dumps(
        dataclasses.asdict(config), sort_keys=True
    )
    again = FitConfig.from_dict(json.loads(json.dumps(values)), "record.safetensors")
    assert again == config and again.sdf_reg == (0.1, 0.005)


def test_a_fit_config_read_back_is_strict_about_keys_and_types():
    with pytest.raises(ConfigError, match="r.json: unknown fit config key.* w_nrmal"):
        FitConfig.from_dict({"w_nrmal": 2.0}, "r.json")
    with pytest.raises(ConfigError, match=r"r.json: sdf_reg is \[0.1\], expected a list of 2"):
        FitConfig.from_dict({"sdf_reg": [0.1]}, "r.json")


@pytest.mark.parametrize(
    ("overrides", "field", "message"),
    [
        ({"init": "sphere"}, "init", "init='sphere': use winding or random"),
        ({"lr_sdf": -1.0}, "lr_sdf", "lr_sdf=-1.0: must be 0 or more"),
        ({"views": 0}, "views", "views=0: must be above 0"),
        ({"w_depth": float("nan")}, "w_depth", "w_depth=nan: must be a finite number"),
        ({"sdf_reg": (0.1, -1.0)}, "sdf_reg", r"sdf_reg=\(0.1, -1.0\): must be 0 or more"),
    ],
)
def test_a_setting_out_of_range_names_its_field(overrides, field, message):
    with pytest.raises(FieldError, match=message) as caught:
        fit_config("default", **overrides)
    assert caught.value.field == field and "--" not in str(caught.value)
    with pytest.raises(FieldError, match=message):
        FitConfig(**overrides)  # the checks hold however the config is made


def test_presets_and_iters_split_in_the_presets_proportion():
    assert fit_config("fast") == PRESETS["fast"]
    config = fit_config("default", iters=80)
    assert (config.iters_sdf, config.iters_offsets) == (30, 50)  # 60 : 100
    with pytest.raises(FieldError, match="preset='quick': use one of default, fast, paper"):
        fit_config("quick")


def test_settings_strings_are_read_as_their_fields_type_or_named_in_the_error():
    assert parse_settings(["w_normal=2", "offsets_in_pass1=true", "sdf_reg=0.1,0.005"]) == {
        "w_normal": 2.0,
        "offsets_in_pass1": True,
        "sdf_reg": (0.1, 0.005),
    }
    for text, message in [
        ("w_normal", "write FIELD=VALUE"),
        ("w_nrmal=2", "no fit setting w_nrmal; known: camera_fov_deg"),
        ("views=2.5", "expected a whole number"),
    ]:
        with pytest.raises(FieldError, match=message) as caught:
            parse_settings([text])
        assert caught.value.field == "settings" and caught.value.value == text
