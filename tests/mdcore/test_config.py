"""StrictConfig: the one round trip of every config md writes to disk, strict about keys and
types, one error line naming the file and the key."""

from __future__ import annotations

import dataclasses
import json

import pytest

from mdcore.config import ConfigError, StrictConfig
from mdcore.errors import FieldError


@dataclasses.dataclass(frozen=True)
class Inner(StrictConfig):
    KIND = "inner config"

    size: tuple[int, int]
    label: str = "a"


@dataclasses.dataclass(frozen=True)
class Example(StrictConfig):
    KIND = "example config"

    name: str
    inner: Inner
    scale: float = 1.0
    count: int = 3
    flag: bool = False
    levels: tuple[int, ...] = (1, 2)
    extra: dict = dataclasses.field(default_factory=dict)
    limit: float | None = None


def example() -> Example:
    return Example("x", Inner((4, 5)), scale=0.5, levels=(3,), extra={"k": [1]}, limit=2.0)


def test_a_config_round_trips_through_dict_and_json_in_field_order():
    config = example()
    assert Example.from_dict(config.to_dict()) == config
    assert Example.from_json(config.to_json(), "c.json") == config
    assert list(json.loads(config.to_json())) == [f.name for f in dataclasses.fields(Example)]
    assert config.to_dict()["inner"] == {"size": [4, 5], "label": "a"}
    assert config.to_json().endswith("}\n")


def test_json_lists_become_tuples_and_integers_floats():
    config = Example.from_dict({"name": "x", "inner": {"size": [1, 2]}, "scale": 2})
    assert config.inner.size == (1, 2) and isinstance(config.inner.size, tuple)
    assert config.scale == 2.0 and isinstance(config.scale, float)
    assert config.levels == (1, 2) and config.limit is None


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (
            [1, 2],
            r"c.json: the example config must be an object with keys name, inner, .*; got list",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "bogus": 1, "Bad": 2},
            r"c.json: unknown example config key\(s\) Bad, bogus; known: name, inner, scale",
        ),
        (
            {"inner": {"size": [1, 2]}},
            r"c.json: missing name; the example config holds name, inner, scale, count, ",
        ),
        ({"name": "x", "inner": {}}, r"missing size; the inner config holds size, label$"),
        ({"name": 3, "inner": {"size": [1, 2]}}, r"c.json: name is 3, expected a string$"),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "count": 2.5},
            r"count is 2.5, expected an integer$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "count": True},
            r"count is true, expected an integer$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "scale": "abc"},
            r'scale is "abc", expected a number$',
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "flag": 1},
            r"flag is 1, expected true or false$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2, 3]}},
            r"size is \[1, 2, 3\], expected a list of 2 integers$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "levels": [1, "a"]},
            r"levels is \[1, \"a\"\], expected a list of integers$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "extra": []},
            r"extra is \[\], expected an object$",
        ),
        (
            {"name": "x", "inner": {"size": [1, 2]}, "limit": "no"},
            r'limit is "no", expected a number or null$',
        ),
        ({"name": "x", "inner": 4}, r"inner is 4, expected an object \(Inner\)$"),
    ],
)
def test_every_mismatch_is_one_error_naming_the_key(values, message):
    with pytest.raises(ConfigError, match=message):
        Example.from_dict(values, "c.json")


@dataclasses.dataclass(frozen=True)
class Ranged(StrictConfig):
    KIND = "ranged config"

    size: int = 1

    def __post_init__(self) -> None:
        if self.size < 1:
            raise FieldError("size", self.size, "must be at least 1")


def test_a_value_out_of_range_names_the_field_and_the_file_it_came_from():
    with pytest.raises(FieldError, match=r"^size=0: must be at least 1$"):
        Ranged.from_dict({"size": 0})
    with pytest.raises(ConfigError, match=r"^c.json: size=0: must be at least 1$"):
        Ranged.from_dict({"size": 0}, "c.json")


def test_files_that_are_not_json_or_not_text_are_one_line(tmp_path):
    path = tmp_path / "c.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match=rf"^{path}: not JSON \(Expecting"):
        Example.load(path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match=rf"^{path}: not a text file; the example config is JSON"):
        Example.load(path)
    with pytest.raises(ConfigError, match=rf"^{tmp_path / 'none.json'}: cannot read it"):
        Example.load(tmp_path / "none.json")
    path.write_text(example().to_json())
    assert Example.load(path) == example()
