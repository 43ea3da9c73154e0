"""``md eval``: metrics of mesh and cloud folders as JSON or a table, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import save_mesh

KEYS = {"mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "nna_cd", "nna_emd", "jsd"}


@pytest.fixture(scope="module")
def md():
    app = build_cli()
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args])

    return invoke


@pytest.fixture
def mesh_folders(tmp_path):
    gen, ref = tmp_path / "gen", tmp_path / "ref"
    for i in range(3):
        save_mesh(trimesh.creation.box((1.0, 0.4 + 0.2 * i, 0.5)), gen / f"box_{i}.obj")
        ball = trimesh.creation.icosphere(1).apply_scale((1.0, 0.5 + 0.2 * i, 1.0))
        save_mesh(ball, ref / f"ball_{i}.ply")
    save_mesh(trimesh.creation.box((1.0, 1.0, 1.0)), ref / "cube.glb")
    (gen / "samples.jsonl").write_text("{}\n")  # what md sample writes beside its meshes
    return gen, ref


def test_mesh_folders_give_the_seven_metrics_as_json(md, mesh_folders):
    gen, ref = mesh_folders
    result = md("eval", gen, ref, "--points", "64", "--json", "--device", "cpu")
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    assert set(metrics) == KEYS
    assert all(np.isfinite(v) for v in metrics.values())
    assert 0 <= metrics["cov_cd"] <= 100 and metrics["nna_emd"] > 50  # boxes are not balls


def test_a_folder_against_itself_and_the_table(md, mesh_folders):
    gen, _ = mesh_folders
    result = md("eval", gen, gen, "--points", "64", "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert "3 generated vs 3 reference shapes, 64 points each, EMD approx" in result.stdout
    rows = {line.split()[0]: line.split()[1:] for line in result.stdout.splitlines()[2:]}
    assert set(rows) == KEYS
    assert rows["mmd_cd"] == ["0.000", "x10^3"] and rows["cov_emd"] == ["100.000", "%"]


def test_npy_clouds_and_exact_emd(md, tmp_path):
    rng = np.random.default_rng(0)
    for name in ("gen", "ref"):
        (tmp_path / name).mkdir()
        for i in range(3):
            np.save(tmp_path / name / f"{i}.npy", rng.normal(size=(100, 3)))
    result = md(
        "eval", tmp_path / "gen", tmp_path / "ref", "--points", "64", "--emd", "exact", "--json"
    )
    assert result.exit_code == 0, result.output
    assert set(json.loads(result.stdout)) == KEYS


def _error_lines(result) -> list[str]:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    return [line for line in result.output.splitlines() if "Error" in line]


def test_a_cloud_with_too_few_points_is_one_line(md, mesh_folders, tmp_path):
    gen, _ = mesh_folders
    ref = tmp_path / "clouds"
    ref.mkdir()
    np.save(ref / "small.npy", np.random.default_rng(0).random((50, 3)))
    errors = _error_lines(md("eval", gen, ref, "--points", "64"))
    assert errors == [
        f"Error: --points 64: {ref / 'small.npy'}: 50 points, fewer than asked for; "
        "ask for 50 or fewer"
    ]


def test_an_empty_folder_is_one_line(md, mesh_folders, tmp_path):
    gen, _ = mesh_folders
    empty = tmp_path / "empty"
    empty.mkdir()
    result = md("eval", gen, empty)
    assert _error_lines(result) == result.output.splitlines()  # nothing else printed
    assert result.output.startswith(f"Error: {empty}: no shapes in it")


def test_help_has_an_example(md):
    result = md("eval", "--help")
    assert result.exit_code == 0
    assert "Example:" in result.output and "md eval samples chairs" in result.output


def test_the_emd_choices_are_the_ones_evaluate_takes():
    from md_cli.commands import eval as eval_command
    from mdcore.eval.emd import EMD_METHODS

    assert eval_command.EMD_METHODS == EMD_METHODS


def test_garbage_named_as_a_mesh_or_cloud_is_one_line_naming_the_file(md, mesh_folders, tmp_path):
    """The issue's probe: md eval on 3,000 random bytes named .obj reported
    "ModuleNotFoundError: charset_normalizer" as the cause."""
    _, ref = mesh_folders
    garbage = np.random.default_rng(49).bytes(3000)
    for name, problem in (
        ("bad.obj", "not a readable .obj file: byte 2 is not UTF-8, so it holds binary garbage"),
        ("bad.npy", "not a readable .npy file: it lacks the header numpy.save writes"),
    ):
        folder = tmp_path / name.replace(".", "_")
        folder.mkdir()
        (folder / name).write_bytes(garbage)
        errors = _error_lines(md("eval", folder, ref, "--points", "64"))
        assert len(errors) == 1 and errors[0].startswith(f"Error: {folder / name}: {problem}")
        assert "charset_normalizer" not in errors[0] and "pickle" not in errors[0]
