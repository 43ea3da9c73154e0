"""camera.json (mdcore.fit.view_camera): its round trip, its bytes, and its errors."""

from __future__ import annotations

import json
import math

import pytest
import torch

from mdcore.config import ConfigError
from mdcore.errors import FieldError, MdError
from mdcore.fit.view_camera import ViewCamera


def test_camera_json_round_trips_and_fills_the_optional_fields():
    camera = ViewCamera.orbit(3, size=40)
    again = ViewCamera.from_json(camera.to_json(), "camera.json")
    assert again == camera
    assert torch.equal(again.cameras().view, camera.cameras().view)
    # the camera looks at the origin from the ring: the origin projects to the image centre
    centre = camera.cameras().project(torch.zeros(1, 3), camera.size)[0, 0]
    torch.testing.assert_close(centre[:2], torch.tensor([20.0, 20.0]))
    assert math.isclose(float(centre[2]), 2.5, rel_tol=1e-6)

    text = json.dumps({"eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0]} | {"fov_deg": 40})
    minimal = ViewCamera.from_json(text[:-1] + ', "size": [30, 20]}', "c.json")
    assert minimal.size == (30, 20) and minimal.near == 0.1 and minimal.depth_unit == 0.001
    assert minimal.eye == (0.0, 0.0, 3.0) and isinstance(minimal.fov_deg, float)


def test_camera_json_is_the_fields_in_order_indented_by_two():
    # md complete writes this file; a rerun of an old command reads it: its bytes must hold
    camera = ViewCamera((0.0, 0.5, 2.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0, (48, 64))
    text = camera.to_json()
    values = json.loads(text)
    assert list(values) == ["eye", "target", "up", "fov_deg", "size", "near", "far", "depth_unit"]
    assert values == {
        "eye": [0.0, 0.5, 2.5],
        "target": [0.0, 0.0, 0.0],
        "up": [0.0, 1.0, 0.0],
        "fov_deg": 30.0,
        "size": [48, 64],
        "near": 0.1,
        "far": 100.0,
        "depth_unit": 0.001,
    }
    assert text == json.dumps(values, indent=2) + "\n"
    assert text.startswith('{\n  "eye": [\n    0.0,\n    0.5,\n    2.5\n  ],\n')


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (
            {"eye": [0, 0, 3], "target": [0, 0, 0], "size": [8, 8]},
            "missing up, fov_deg; the camera file holds eye, target, up, fov_deg, size",
        ),
        ({**ViewCamera.orbit(0).__dict__, "fov": 3}, "unknown camera file key.* fov; known: eye"),
        ({**ViewCamera.orbit(0).__dict__, "size": [8]}, r"size is \[8\], expected a list of 2 int"),
        ({**ViewCamera.orbit(0).__dict__, "size": [8, 0]}, r"size=\(8, 0\): must be at least 1"),
        ({**ViewCamera.orbit(0).__dict__, "eye": [1, 2]}, r"eye is \[1, 2\], expected a list of 3"),
        ({**ViewCamera.orbit(0).__dict__, "eye": [0, 0, 0]}, "eye=.*: must not be the target"),
        ({**ViewCamera.orbit(0).__dict__, "fov_deg": 180}, r"fov_deg=180.0: must be in \(0, 180\)"),
        ({**ViewCamera.orbit(0).__dict__, "near": 5, "far": 2}, r"far=2.0: must be above near"),
        ({**ViewCamera.orbit(0).__dict__, "near": 0}, r"near=0.0: must be above 0"),
        ({**ViewCamera.orbit(0).__dict__, "depth_unit": -1}, r"depth_unit=-1.0: must be above 0"),
        (
            {**ViewCamera.orbit(0).__dict__, "size": [100_000, 100_000]},
            r"size=\(100000, 100000\): over the 16,777,216 pixels md renders and fits a view at",
        ),
        ([1, 2], "the camera file must be an object"),
    ],
)
def test_a_bad_camera_file_is_one_line_naming_the_file_and_the_field(tmp_path, values, message):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ConfigError, match=message) as caught:
        ViewCamera.load(path)
    assert "\n" not in str(caught.value) and str(caught.value).startswith(f"{path}: ")
    if "=" not in message:  # a key or a type, not a range: where the fields are listed
        assert str(caught.value).endswith("(docs/generation.md lists the fields)")


def test_a_camera_file_of_garbage_bytes_or_none_at_all_is_one_line(tmp_path):
    path = tmp_path / "camera.json"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(MdError, match="not a text file; the camera file is JSON") as caught:
        ViewCamera.load(path)
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)
    with pytest.raises(MdError, match="cannot read it"):
        ViewCamera.load(tmp_path / "missing.json")


def test_a_camera_built_in_code_names_the_field_it_cannot_take():
    with pytest.raises(FieldError, match=r"fov_deg=0.0: must be in \(0, 180\)") as caught:
        ViewCamera((0.0, 0.0, 2.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, (8, 8))
    assert caught.value.field == "fov_deg"
    with pytest.raises(FieldError, match="view=8: give 0 to 7"):
        ViewCamera.orbit(8)


def test_the_opposite_camera_looks_back_through_the_target():
    camera = ViewCamera((1.0, 0.5, 2.0), (0.1, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0, (8, 8))
    back = camera.opposite()
    assert back.eye == pytest.approx((-0.8, -0.5, -2.0)) and back.target == camera.target
    assert back.opposite().eye == pytest.approx(camera.eye)
