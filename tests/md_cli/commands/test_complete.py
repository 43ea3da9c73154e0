"""md complete: files out, held entries, scores against the mesh, the camera.json round trip
and one-line errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.fit.view_camera import ViewCamera
from tests.runs import record_state as state

FAST = ("--n", "2", "--steps", "3", "--fit-preset", "fast", "--device", "cpu")


@pytest.fixture(scope="module")
def cli():
    return build_cli()


@pytest.fixture(scope="module")
def box_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("box") / "box.obj"
    trimesh.creation.box([0.5, 0.3, 0.4]).export(path)
    return path


def complete(cli, run, out, *args, code: int = 0):
    result = CliRunner().invoke(cli, ["complete", str(run), "--out", str(out), *args])
    assert result.exit_code == code, result.output
    return result


@pytest.fixture(scope="module")
def from_mesh(cli, tiny_unet_run, box_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("complete-mesh")
    args = ("--mesh", str(box_file), "--view", "2", "--size", "48", "--eval-points", "2000")
    result = complete(cli, tiny_unet_run, out, *args, *FAST)
    return out, result.output


def test_complete_writes_the_fit_the_completions_and_their_scores(from_mesh):
    out, output = from_mesh
    lines = [json.loads(line) for line in (out / "complete.jsonl").read_text().splitlines()]
    assert [line["name"] for line in lines] == ["one_view", "complete_0000", "complete_0001"]
    assert [line.get("seed") for line in lines] == [None, 0, 1]
    fit = lines[0]
    assert 0 < fit["known_vertices"] < fit["vertices"]
    for line in lines:
        assert math.isfinite(line["chamfer"]) and 0 < line["chamfer"] < 0.5
        assert 0 <= line["f_score"] <= 1 and line["faces"] > 0
        assert len(trimesh.load(out / line["mesh"], process=False).faces) == line["faces"]
    assert f"{fit['known_vertices']} of {fit['vertices']} vertices known" in output
    assert f"one-view fit {fit['chamfer']:.3e}" in output
    assert (out / "complete.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    camera = ViewCamera.load(out / "camera.json")
    assert camera == ViewCamera.orbit(2, size=48)
    assert np.load(out / "depth.npy").shape == (48, 48)


def test_known_entries_equal_the_fit_and_seeds_change_only_the_rest(from_mesh):
    out, _ = from_mesh
    known = torch.from_numpy(np.load(out / "known.npy"))[:, None].expand(-1, 4)
    fit = state(out / "one_view.safetensors")
    first, second = (
        state(out / "complete_0000.safetensors"),
        state(out / "complete_0001.safetensors"),
    )
    for x in (first, second):
        assert torch.equal(x[known], fit[known])
    changed = first != second
    assert changed.any() and not changed[known].any()


def test_the_written_view_gives_the_same_completion(cli, tiny_unet_run, from_mesh, tmp_path):
    out, _ = from_mesh
    args = ("--depth", str(out / "depth.npy"), "--camera", str(out / "camera.json"))
    complete(cli, tiny_unet_run, tmp_path, *args, *FAST)
    assert np.array_equal(np.load(tmp_path / "known.npy"), np.load(out / "known.npy"))
    for name in ("one_view", "complete_0000", "complete_0001"):
        assert torch.equal(
            state(tmp_path / f"{name}.safetensors"), state(out / f"{name}.safetensors")
        )
    line = json.loads((tmp_path / "complete.jsonl").read_text().splitlines()[0])
    assert "chamfer" not in line  # no mesh: nothing to score against


def one_line_error(result, *parts: str) -> None:
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.output.count("Error:") == 1
    for part in parts:
        assert part in result.output, result.output


def test_a_depth_of_the_wrong_size_or_a_camera_missing_fields_is_one_line(
    cli, tiny_unet_run, tmp_path
):
    camera = ViewCamera.orbit(0, size=32)
    (tmp_path / "camera.json").write_text(camera.to_json())
    np.save(tmp_path / "depth.npy", np.full((30, 32), 2.0, np.float32))
    given = ("--depth", str(tmp_path / "depth.npy"), "--camera", str(tmp_path / "camera.json"))
    result = complete(cli, tiny_unet_run, tmp_path / "o", *given, *FAST, code=1)
    one_line_error(result, "[30, 32] (height, width)", "says size [32, 32]")

    values = json.loads(camera.to_json())
    del values["fov_deg"], values["size"]
    (tmp_path / "camera.json").write_text(json.dumps(values))
    result = complete(cli, tiny_unet_run, tmp_path / "o", *given, *FAST, code=1)
    one_line_error(result, "camera.json: missing fov_deg, size; the camera file holds eye, ")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "give the view as --mesh FILE"),
        (("--depth", "d.npy"), "--depth needs --camera"),
        (("--depth", "d.npy", "--camera", "c.json", "--view", "1"), "--view and --size go with"),
        (
            ("--mesh", "m.obj", "--steps", "4", "--free-last", "4"),
            "--free-last 4: must be 0 to 3: fewer than the 4 steps",
        ),
    ],
)
def test_bad_arguments_are_one_line(cli, tmp_path, args, message):
    result = CliRunner().invoke(cli, ["complete", str(tmp_path), "--out", str(tmp_path), *args])
    one_line_error(result, message)


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (
            ("--size", "100000"),
            "Error: --size 100000: a view of 100,000 x 100,000 px would take about 3,000.0 GB to "
            "render and fit to (about 300 bytes a pixel), over the 16,777,216 pixels a view may "
            "have; give 4096 or less\n",
        ),
        (
            ("--n", "100000"),
            "Error: --n 100000: complete.png would be 784 x 26,000,264 px and take about 733.8 GB "
            "to lay out, over the 150,000,000 pixels a sheet may have; at most 734\n",
        ),
    ],
)
def test_sizes_beyond_what_md_can_hold_are_one_line_before_any_work(cli, tmp_path, args, line):
    """--size 100000 would render a 10^10-pixel view; --n 100000 lay out a sheet of 100,001
    rows after all the work. Both are refused before the run loads (tmp_path is no run: that
    error would come next) and before anything is written."""
    out = tmp_path / "o"
    given = ["complete", str(tmp_path), "--out", str(out), "--mesh", "m.obj"]
    result = CliRunner().invoke(cli, [*given, *args])
    assert result.exit_code == 1 and result.output == line
    assert not out.exists()
    for fits in (("--size", "4096"), ("--n", "734")):
        result = CliRunner().invoke(cli, [*given, *fits])
        assert result.exit_code == 1 and fits[0] not in result.output, result.output


# what the view determines, checked against the files the view was written to -------------


def written_view(out):
    """The view md complete wrote (OUT/depth.npy of OUT/camera.json) and the grid of its
    records."""
    from mdcore import get
    from mdcore.fit.depth_view import load_depth
    from mdcore.records.record import load_record

    record = load_record(out / "one_view.safetensors")
    grid = get("grid", record.grid)(resolution=record.resolution)
    return load_depth(out / "depth.npy", ViewCamera.load(out / "camera.json")), grid


def test_the_known_vertices_are_the_free_space_and_the_surface_shell_the_view_sees(from_mesh):
    """known.npy, the vertices every completion holds at the fit's values, are those in front
    of the depth the view saw or within TOLERANCE_STEPS lattice steps behind it; the rest
    (occluded, or off the image) are generated. Both kinds are present, so an inverted or
    emptied mask fails."""
    from mdcore.diffusion.completion import TOLERANCE_STEPS
    from mdcore.fit.depth_view import behind_surface

    out, _ = from_mesh
    view, grid = written_view(out)
    behind = behind_surface(view, torch.from_numpy(grid.verts)).numpy()
    known = np.load(out / "known.npy")
    in_front, shell = behind < 0, (behind >= 0) & (behind <= TOLERANCE_STEPS * grid.spacing)
    assert in_front.sum() > 10 and shell.sum() > 5 and (~(in_front | shell)).sum() > 10
    np.testing.assert_array_equal(known, in_front | shell)


def test_the_completions_reproduce_the_depth_the_view_saw(from_mesh):
    """Rendered from camera.json with md's renderer, every completion covers the pixels the
    view saw a surface at, at the depth depth.npy holds, within a quarter of a lattice step
    (median over the pixels): the seen surface runs between held vertices. A completion
    that generated the seen surface instead (the mask inverted) misses it by more than a
    step (measured: median 0.21 against 0.023 here, the lattice step being 0.14)."""
    from md_cli import components
    from mdcore.fit.depth_view import render_view
    from mdcore.geometry.mesh_io import load_mesh

    out, _ = from_mesh
    view, grid = written_view(out)
    seen = view.mask.numpy()
    renderer = components.renderer("auto", "cpu")
    lines = [json.loads(line) for line in (out / "complete.jsonl").read_text().splitlines()]
    for line in lines[1:]:
        mesh = load_mesh(out / line["mesh"], normalize=False)
        rendered = render_view(mesh, view.camera, renderer)
        both = seen & rendered.mask.numpy()
        assert both.sum() >= 0.9 * seen.sum(), line["name"]
        error = np.abs(rendered.depth.numpy() - view.depth.numpy())[both]
        assert np.median(error) <= grid.spacing / 4, (line["name"], np.median(error))
