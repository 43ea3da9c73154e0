"""``md eval``: metrics with intervals, the valid share and the oracle, of mesh and cloud folders
as JSON or a table; one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import save_mesh

KEYS_IN_ORDER = ["mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "nna_cd", "nna_emd", "jsd"]
KEYS = set(KEYS_IN_ORDER)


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


#: quick settings: the bootstrap and the draws are cheap, but tests run many
QUICK = ("--points", "64", "--bootstrap", "50", "--draws", "2", "--device", "cpu")


def test_mesh_folders_give_the_seven_metrics_with_intervals_as_json(md, mesh_folders):
    gen, ref = mesh_folders
    result = md("eval", gen, ref, *QUICK, "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert set(out) == {"settings", "shapes", "metrics", "oracle", "valid"}
    assert out["settings"] == {
        "points": 64,
        "emd": "exact",  # auto on the CPU
        "emd_points": 64,  # at most --points
        "draws": 2,
        "bootstrap": 50,
        "seed": 0,
        "level": 0.95,
    }
    assert out["shapes"] == {"gen": 3, "ref": 4, "oracle": None}
    metrics = out["metrics"]
    assert set(metrics) == KEYS and out["oracle"] is None
    for key, entry in metrics.items():
        assert set(entry) == {"value", "low", "high"}
        assert all(np.isfinite(v) for v in entry.values()), key
        assert entry["low"] <= entry["value"] <= entry["high"], key
    assert 0 <= metrics["cov_cd"]["value"] <= 100 and metrics["nna_emd"]["value"] > 50
    # boxes are valid samples (watertight, one part, inside [-0.5, 0.5]^3)
    assert out["valid"] == {
        "count": 3,
        "meshes": 3,
        "share": {"value": 100.0, "low": 100.0, "high": 100.0},
        "failures": {"open": 0, "fragmented": 0, "outside": 0},
    }


def test_the_same_seed_gives_the_same_numbers(md, mesh_folders):
    gen, ref = mesh_folders
    first, again = (md("eval", gen, ref, *QUICK, "--json").stdout for _ in range(2))
    assert first == again
    other = json.loads(md("eval", gen, ref, *QUICK, "--json", "--seed", "1").stdout)
    assert other["metrics"] != json.loads(first)["metrics"]


def test_a_folder_against_itself_and_the_table(md, mesh_folders):
    gen, _ = mesh_folders
    result = md("eval", gen, gen, *QUICK)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == (
        "3 generated vs 3 reference shapes, 64 points each (EMD: 64 of them, exact), "
        "2 draws, 50 bootstrap replicates, seed 0"
    )
    assert lines[1].split() == ["metric", "value", "95%", "interval", "scale"]
    rows = {line.split()[0]: line.split()[1:] for line in lines[2:]}
    assert list(rows) == [*KEYS_IN_ORDER, "valid", "open", "fragmented", "outside"]
    assert rows["mmd_cd"][0] == "0.000" and rows["mmd_cd"][-1] == "x10^3"
    assert rows["cov_emd"][0] == "100.000" and rows["cov_emd"][-1] == "%"
    assert rows["valid"][:4] == ["100.000", "[100.000,", "100.000]", "%"]
    assert " ".join(rows["valid"][4:]) == "(3 of 3 meshes)"
    assert rows["open"] == rows["fragmented"] == rows["outside"] == ["0"]


def test_the_valid_share_counts_each_failure_of_hand_made_meshes(md, tmp_path):
    """A closed box is valid; a box minus a face is open; a box with a far small box holding
    10% of the area is fragmented; a box reaching x = 0.6 is outside the grid."""
    gen, ref = tmp_path / "gen", tmp_path / "ref"
    closed = trimesh.creation.box((0.8, 0.8, 0.8))
    main = trimesh.creation.box((0.5, 0.5, 0.5)).apply_translation((-0.15, 0, 0))
    side = np.sqrt(main.area / 9 / 6)
    small = trimesh.creation.box((side,) * 3).apply_translation((0.3, 0, 0))
    save_mesh(closed, gen / "closed.obj")
    save_mesh(trimesh.Trimesh(closed.vertices, closed.faces[1:]), gen / "open.obj")
    save_mesh(trimesh.util.concatenate([main, small]), gen / "fragmented.obj")
    save_mesh(trimesh.creation.box((1.2, 0.5, 0.5)), gen / "outside.obj")
    for i in range(3):
        save_mesh(trimesh.creation.icosphere(1).apply_scale(0.3 + 0.05 * i), ref / f"{i}.obj")
    result = md("eval", gen, ref, *QUICK, "--json")
    assert result.exit_code == 0, result.output
    valid = json.loads(result.stdout)["valid"]
    assert (valid["count"], valid["meshes"]) == (1, 4)
    assert valid["share"]["value"] == 25.0
    assert valid["share"]["low"] <= 25.0 <= valid["share"]["high"]
    assert valid["failures"] == {"open": 1, "fragmented": 1, "outside": 1}
    table = md("eval", gen, ref, *QUICK).stdout.splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in table[2:]}
    assert rows["valid"][0] == "25.000" and " ".join(rows["valid"][4:]) == "(1 of 4 meshes)"
    assert rows["open"] == rows["fragmented"] == rows["outside"] == ["1"]


def test_the_oracle_is_scored_against_the_references_alike(md, mesh_folders, tmp_path):
    gen, ref = mesh_folders
    oracle = tmp_path / "oracle"
    for i in range(3):
        save_mesh(
            trimesh.creation.icosphere(1).apply_scale((1.0, 0.6 + 0.2 * i, 1.0)),
            oracle / f"{i}.ply",
        )
    out = json.loads(md("eval", gen, ref, *QUICK, "--oracle", oracle, "--json").stdout)
    assert out["shapes"] == {"gen": 3, "ref": 4, "oracle": 3}
    assert set(out["oracle"]) == KEYS
    assert all(e["low"] <= e["value"] <= e["high"] for e in out["oracle"].values())
    # balls against balls lie closer than boxes against balls
    assert out["oracle"]["mmd_cd"]["value"] < out["metrics"]["mmd_cd"]["value"]
    alone = json.loads(md("eval", gen, ref, *QUICK, "--json").stdout)
    assert alone["metrics"] == out["metrics"]  # the oracle changes nothing of GEN's row
    result = md("eval", gen, ref, *QUICK, "--oracle", oracle)
    lines = result.stdout.splitlines()
    assert lines[0].startswith("3 generated vs 4 reference shapes (oracle: 3), ")
    assert lines[1].split() == [
        "metric",
        "value",
        "95%",
        "interval",
        "oracle",
        "95%",
        "interval",
        "scale",
    ]
    jsd = lines[2 + KEYS_IN_ORDER.index("jsd")].split()
    assert jsd[0] == "jsd" and float(jsd[4]) == pytest.approx(
        out["oracle"]["jsd"]["value"], abs=1e-3
    )


def test_an_oracle_of_another_size_is_warned_of(md, mesh_folders):
    gen, ref = mesh_folders  # 3 and 4 shapes
    result = md("eval", gen, ref, *QUICK, "--oracle", ref, "--json")
    assert result.exit_code == 0, result.output
    assert (
        "Warning: --oracle holds 4 shapes and GEN 3: COV and 1-NNA depend on the set size, "
        "so the oracle's are comparable only at GEN's size"
    ) in result.stderr


def test_npy_clouds_have_no_valid_share_and_take_the_exact_emd(md, tmp_path):
    rng = np.random.default_rng(0)
    for name in ("gen", "ref"):
        (tmp_path / name).mkdir()
        for i in range(3):
            np.save(tmp_path / name / f"{i}.npy", rng.normal(size=(100, 3)))
    result = md(
        "eval",
        tmp_path / "gen",
        tmp_path / "ref",
        *QUICK,
        "--emd",
        "approx",
        "--emd-points",
        "16",
        "--json",
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert set(out["metrics"]) == KEYS and out["valid"] is None
    assert (out["settings"]["emd"], out["settings"]["emd_points"]) == ("approx", 16)
    table = md("eval", tmp_path / "gen", tmp_path / "ref", *QUICK).stdout.splitlines()
    assert [line.split()[0] for line in table[2:]] == KEYS_IN_ORDER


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


def _log(folder, families: dict[str, str | None]) -> None:
    """``folder/samples.jsonl`` as md sample writes it: a line per mesh file, with its family
    (None: a line without one, as an unconditional model's)."""
    lines = []
    for index, (mesh, family) in enumerate(families.items()):
        line = {"index": index, "mesh": mesh, "seed": index}
        lines.append(line if family is None else {**line, "family": family, "guidance": 1.0})
    (folder / "samples.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))


@pytest.fixture
def mixed_set(mesh_folders, tmp_path):
    """GEN of the mesh folders holding, in one samples.jsonl, three boxes of family "chair",
    two balls of "table" and a ball of no family; and a folder of the boxes alone."""
    gen, ref = mesh_folders
    families = {f"box_{i}.obj": "chair" for i in range(3)}
    for i, family in enumerate(("table", "table", None)):
        ball = trimesh.creation.icosphere(1).apply_scale((0.6 + 0.2 * i, 1.0, 1.0))
        save_mesh(ball, gen / f"ball_{i}.ply")
        families[f"ball_{i}.ply"] = family
    _log(gen, families)
    chairs = tmp_path / "chairs"
    chairs.mkdir()
    for i in range(3):
        (chairs / f"box_{i}.obj").write_bytes((gen / f"box_{i}.obj").read_bytes())
    return gen, ref, chairs


def test_family_scores_its_samples_as_a_folder_of_them_alone(md, mixed_set):
    gen, ref, chairs = mixed_set
    picked = md("eval", gen, ref, *QUICK, "--family", "chair", "--json")
    assert picked.exit_code == 0, picked.output
    alone = json.loads(md("eval", chairs, ref, *QUICK, "--json").stdout)
    out = json.loads(picked.stdout)
    assert out["settings"] == {**alone["settings"], "family": "chair"}
    assert out["shapes"] == alone["shapes"] == {"gen": 3, "ref": 4, "oracle": None}
    assert out["metrics"] == alone["metrics"] and out["valid"] == alone["valid"]
    whole = json.loads(md("eval", gen, ref, *QUICK, "--json").stdout)
    assert whole["metrics"] != out["metrics"]  # the balls moved the whole set's numbers
    table = md("eval", gen, ref, *QUICK, "--family", "table").stdout.splitlines()
    assert table[0].startswith("2 generated (family table) vs 4 reference shapes, ")


def test_a_set_of_several_families_is_scored_whole_with_a_note(md, mixed_set, tmp_path):
    gen, ref, _ = mixed_set
    result = md("eval", gen, ref, *QUICK, "--json")
    assert result.exit_code == 0, result.output
    assert (
        f"Note: {gen} mixes the families chair, table, (none); --family NAME scores one alone"
    ) in result.stderr.splitlines()
    (gen / "samples.jsonl").unlink()  # the same files as a folder of no sample set
    plain = md("eval", gen, ref, *QUICK, "--json")
    assert plain.stdout == result.stdout and "Note" not in plain.stderr


def test_a_set_of_one_family_has_no_note(md, mixed_set):
    _, ref, chairs = mixed_set
    _log(chairs, {f"box_{i}.obj": "chair" for i in range(3)})
    result = md("eval", chairs, ref, *QUICK, "--json")
    assert result.exit_code == 0 and "Note" not in result.stderr
    assert "family" not in json.loads(result.stdout)["settings"]


def test_family_reads_each_sample_set_under_gen(md, mixed_set, tmp_path):
    """md demo's layout: a sample set per family, OUT/chair and OUT/table."""
    gen, ref, chairs = mixed_set
    nested = tmp_path / "nested"
    nested.mkdir()
    chairs.rename(nested / "chair")
    _log(nested / "chair", {f"box_{i}.obj": "chair" for i in range(3)})
    (nested / "table").mkdir()
    save_mesh(trimesh.creation.icosphere(1), nested / "table" / "ball.ply")
    _log(nested / "table", {"ball.ply": "table"})
    picked = md("eval", nested, ref, *QUICK, "--family", "chair", "--json")
    assert picked.exit_code == 0, picked.output
    alone = md("eval", nested / "chair", ref, *QUICK, "--json")
    assert json.loads(picked.stdout)["metrics"] == json.loads(alone.stdout)["metrics"]
    assert "mixes the families chair, table;" in md("eval", nested, ref, *QUICK).stderr


def test_an_unknown_family_is_one_line_naming_the_families_the_set_holds(md, mixed_set):
    gen, ref, _ = mixed_set
    result = md("eval", gen, ref, "--family", "sofa")
    assert (
        _error_lines(result)
        == result.output.splitlines()
        == [
            f"Error: --family sofa: no sample of {gen} is of this family; it holds chair, "
            "table, (none)"
        ]
    )


def test_family_of_a_set_of_no_family_is_one_line(md, mesh_folders):
    gen, ref = mesh_folders  # samples.jsonl lists no mesh
    result = md("eval", gen, ref, "--family", "chair")
    assert _error_lines(result) == [
        f"Error: --family chair: no sample of {gen} is of this family; none of its samples has one"
    ]


def test_family_of_a_folder_without_samples_jsonl_is_one_line(md, mesh_folders):
    _, ref = mesh_folders
    result = md("eval", ref, ref, "--family", "chair")
    assert (
        _error_lines(result)
        == result.output.splitlines()
        == [
            f"Error: --family chair: {ref} holds no samples.jsonl, so its shapes have no family; "
            "give the folder md sample --family wrote, or drop --family"
        ]
    )


# scale and translation: every shape is scored at longest side 1 about its box's centre ------

#: a uniform scale and a shift far beyond the grid, and a second pair for REF's copy
BIG, FAR = 2.7, (3.0, -1.0, 0.5)
SMALL, NEAR = 0.3, (-0.2, 0.1, 0.05)


def _moved_copy(folder, copy, scale: float, shift) -> None:
    """Every shape file of ``folder`` under the same name in ``copy``, its coordinates
    multiplied by ``scale`` and moved by ``shift`` (meshes keep their faces)."""
    copy.mkdir()
    for path in sorted(folder.iterdir()):
        if path.suffix == ".npy":
            np.save(copy / path.name, np.load(path) * scale + np.asarray(shift))
        elif path.suffix in (".obj", ".ply", ".glb"):
            mesh = trimesh.load(path, force="mesh", process=False)
            save_mesh(mesh.apply_scale(scale).apply_translation(shift), copy / path.name)


@pytest.fixture
def cloud_folders(tmp_path):
    """Three Gaussian clouds, squashed alike, and three of other widths as references."""
    rng = np.random.default_rng(7)
    gen, ref = tmp_path / "cgen", tmp_path / "cref"
    for folder, widths in ((gen, (1.0, 0.5, 0.3)), (ref, (1.0, 0.8, 0.8))):
        folder.mkdir()
        for i in range(3):
            np.save(folder / f"{i}.npy", rng.normal(size=(100, 3)) * widths)
    return gen, ref


#: the fixture of each kind of shape set
FOLDERS = {"meshes": "mesh_folders", "clouds": "cloud_folders"}


@pytest.mark.parametrize("kind", list(FOLDERS))
def test_scaled_and_moved_copies_of_both_sets_score_the_same(md, kind, request, tmp_path):
    """md eval normalises each shape to longest side 1 about its box's centre, so a set
    blown up 2.7x and moved far outside the grid, scored against references shrunk to 0.3x,
    gives the metrics of the originals (the points differ by float rounding alone)."""
    gen, ref = request.getfixturevalue(FOLDERS[kind])
    big, small = tmp_path / "big", tmp_path / "small"
    _moved_copy(gen, big, BIG, FAR)
    _moved_copy(ref, small, SMALL, NEAR)
    plain = md("eval", gen, ref, *QUICK, "--json")
    moved = md("eval", big, small, *QUICK, "--json")
    assert plain.exit_code == moved.exit_code == 0, plain.output + moved.output
    plain, moved = json.loads(plain.stdout)["metrics"], json.loads(moved.stdout)["metrics"]
    for key in KEYS_IN_ORDER:
        for part in ("value", "low", "high"):
            assert moved[key][part] == pytest.approx(plain[key][part], rel=1e-4, abs=1e-4), key
    # a set unlike its references: the numbers compared are not all zeros or 100s
    assert plain["mmd_cd"]["value"] > 1 and plain["nna_cd"]["value"] > 50


@pytest.mark.parametrize("kind", list(FOLDERS))
def test_a_set_against_its_scaled_copy_is_a_perfect_match(md, kind, request, tmp_path):
    """GEN against GEN blown up and moved: after normalisation every shape meets its own
    copy, drawn at the same points, so MMD and JSD are ~0 (float rounding), every reference
    is covered (COV 100%) and every shape's nearest neighbour is its copy in the other set,
    which 1-NN classifies wrongly every time (1-NNA 0%)."""
    gen, _ = request.getfixturevalue(FOLDERS[kind])
    big = tmp_path / "big"
    _moved_copy(gen, big, BIG, FAR)
    result = md("eval", gen, big, *QUICK, "--json")
    assert result.exit_code == 0, result.output
    metrics = {key: entry["value"] for key, entry in json.loads(result.stdout)["metrics"].items()}
    # in md eval's units: MMD-CD x10^3, MMD-EMD x10^2, JSD x10^3; a box against a ball of
    # the fixture scores ~38, ~18 and ~680 (the test above): 1e-3 is float rounding
    assert metrics["mmd_cd"] < 1e-3 and metrics["mmd_emd"] < 1e-3 and metrics["jsd"] < 1e-3
    assert metrics["cov_cd"] == metrics["cov_emd"] == 100.0
    assert metrics["nna_cd"] == metrics["nna_emd"] == 0.0
