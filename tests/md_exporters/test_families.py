"""Models of families: md export adds a ``label`` input and model.json's ``families``; the
runtime feeds the label, samples a family with guidance as torch does, and refuses a family
the model does not have in one line. An unconditional export is as it was."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from md_exporters.export import check_parity
from md_exporters.model_json import ModelFileError
from md_exporters.runtime import InputError, OnnxModel, main
from md_models import bundled_onnx
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.torch_pipeline import from_run
from mdcore.errors import FieldError
from mdcore.train.checkpoint import load_checkpoint
from tests.md_exporters.conftest import FAMILIES
from tests.md_exporters.test_runtime import run_without_torch

#: the label of no family in a model of :data:`FAMILIES`
NONE = len(FAMILIES)

#: what the runtime and torch sample in the comparisons: deterministic DDIM, batches of 2
SAMPLING = {"sampler": "ddim", "steps": 4, "batch": 2}
SEEDS = [3, 4, 5]


def eps_of_both(exported, label: int) -> tuple[np.ndarray, np.ndarray]:
    """eps of the run's EMA network in torch and of its export in onnxruntime, on inputs the
    export never saw, every row of ``label``."""
    checkpoint = load_checkpoint(exported.run, "cpu")
    g = torch.Generator().manual_seed(1234)
    x = torch.randn(2, checkpoint.grid.num_verts, 4, generator=g)
    t = torch.randint(0, 1000, (2,), generator=g)
    labels = torch.full((2,), label)
    with torch.no_grad():
        expected = checkpoint.model(x, t, labels).numpy()
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    feeds = {"x": x.numpy(), "t": t.numpy(), "label": labels.numpy()}
    return expected, session.run(["eps"], feeds)[0]


def copy_export(exported, folder: Path) -> Path:
    path = folder / "model.onnx"
    shutil.copy(exported.onnx, path)
    shutil.copy(exported.onnx.with_suffix(".json"), path.with_suffix(".json"))
    return path


def edit_json(path: Path, *, keep_digest: bool = False, drop=(), **changes) -> None:
    """model.json beside ``path`` edited by hand: ``drop`` keys removed, ``changes`` set, and
    ``fields_sha256`` dropped (an export from before it) unless ``keep_digest``."""
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    for key in (*drop, *(() if keep_digest else ("fields_sha256",))):
        meta.pop(key, None)
    meta.update(changes)
    meta_path.write_text(json.dumps(meta))


def run_main(*args) -> tuple[int, list[str]]:
    """The runtime's command line in this process: exit code and every line of stderr."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, err.getvalue().replace("\r", "\n").strip().splitlines()


# the export --------------------------------------------------------------------------------


def test_an_export_of_families_takes_a_label_and_names_them(exported_families):
    session = ort.InferenceSession(str(exported_families.onnx), providers=["CPUExecutionProvider"])
    x, t, label = session.get_inputs()
    assert (x.name, t.name) == ("x", "t")
    assert (label.name, label.type, label.shape) == ("label", "tensor(int64)", [x.shape[0]])
    assert isinstance(x.shape[0], str)  # one symbolic batch for all three
    meta = exported_families.meta
    assert meta["families"] == list(FAMILIES)
    assert meta["denoiser"]["config"]["num_classes"] == NONE
    assert OnnxModel.load(exported_families.onnx, threads=1).families == FAMILIES


def test_an_export_of_families_agrees_with_torch_for_a_family_and_for_none(exported_families):
    assert all(0 <= f["max_rel_error"] <= 1e-4 for f in exported_families.meta["parity"])
    eps = {}
    for label in (0, 1, NONE):
        expected, got = eps_of_both(exported_families, label)
        assert np.abs(expected).max() > 1e-6  # trained weights: eps is not the zero init
        assert np.abs(got - expected).max() <= 1e-4 * np.abs(expected).max(), label
        eps[label] = got
    # the label input is wired: each label gives other eps, by far more than the tolerance
    scale = np.abs(eps[NONE]).max()
    assert np.abs(eps[0] - eps[NONE]).max() > 1e-2 * scale
    assert np.abs(eps[0] - eps[1]).max() > 1e-2 * scale


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_the_parity_check_covers_a_family_and_no_family(exported_families):
    """A torch reference that ignores the family, or one that never sees no family, fails
    the export's own parity check: both kinds of label are among its inputs."""
    network = load_checkpoint(exported_families.run, "cpu").model
    num_verts = network.grid.num_verts

    def worst(reference) -> float:
        figures = check_parity(reference, exported_families.onnx, num_verts, "fp32", NONE)
        return max(f.max_rel_error for f in figures)

    assert worst(network) <= 1e-4
    assert worst(lambda x, t, label: network(x, t, torch.full_like(label, NONE))) > 1e-2
    assert worst(lambda x, t, label: network(x, t, label.clamp(max=NONE - 1))) > 1e-2


@pytest.mark.parametrize("tiny_run", ["unet3d", "gnn"], indirect=True)
def test_an_unconditional_export_is_as_it_was(exported):
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    assert [arg.name for arg in session.get_inputs()] == ["x", "t"]
    meta = exported.meta
    assert "families" not in meta
    # the digest covers the fields it covered before md had families, no more
    picked = {k: meta[k] for k in ("format_version", "grid", "deform_scale", "schedule", "sha256")}
    text = json.dumps(picked, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    assert meta["fields_sha256"] == hashlib.sha256(text.encode("ascii")).hexdigest()
    model = OnnxModel.load(exported.onnx, threads=1)
    assert model.families == () and model.pipeline().families == ()


def test_a_model_json_without_families_loads():
    # the bundled model was exported before md had families
    assert "families" not in json.loads(bundled_onnx().with_suffix(".json").read_text())
    model = OnnxModel.load(bundled_onnx(), threads=1)
    assert model.families == () and model.pipeline().families == ()


# model.json against the graph ----------------------------------------------------------------


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_families_are_covered_by_the_digest(exported_families, tmp_path):
    path = copy_export(exported_families, tmp_path)
    edit_json(path, keep_digest=True, families=list(reversed(FAMILIES)))  # labels swapped
    with pytest.raises(ModelFileError) as caught:
        OnnxModel.load(path)
    assert str(caught.value) == (
        f"{path.with_suffix('.json')}: its grid, deform_scale, schedule, sha256 or families are "
        "not what md export wrote (fields_sha256 does not match them); restore the file, or "
        "re-export the model"
    )


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_a_graph_with_a_label_needs_families_in_model_json(exported_families, tmp_path):
    path = copy_export(exported_families, tmp_path)
    edit_json(path, drop=["families"])
    expected = (
        f"{path} takes a label (a model of families), but {path.with_suffix('.json')} names no "
        "families; the two files come from different exports"
    )
    with pytest.raises(ModelFileError, match=re.escape(expected)):
        OnnxModel.load(path)


@pytest.mark.parametrize("tiny_run", ["unet3d"], indirect=True)
def test_families_in_model_json_need_a_graph_with_a_label(exported, tmp_path):
    path = copy_export(exported, tmp_path)
    edit_json(path, families=list(FAMILIES))
    expected = (
        f"{path.with_suffix('.json')} names the families ball, blob, but {path} takes no "
        "label; the two files come from different exports"
    )
    with pytest.raises(ModelFileError, match=re.escape(expected)):
        OnnxModel.load(path)


# the runtime -------------------------------------------------------------------------------


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_the_bare_network_takes_a_label(exported_families):
    model = OnnxModel.load(exported_families.onnx, threads=1)
    x = np.random.default_rng(0).standard_normal((2, model.grid.num_verts, 4)).astype("f4")
    t = np.array([10, 900])
    none = model(x, t)
    assert np.array_equal(none, model(x, t, np.array([NONE, NONE])))  # None: no family
    assert np.abs(model(x, t, np.array([0, 1])) - none).max() > 1e-2 * np.abs(none).max()
    with pytest.raises(InputError, match=r"^label must hold one family per sample, \[2\]; got"):
        model(x, t, np.array([0, 1, 1]))
    message = r"^label \[0, 3\]: the model's labels are 0..1 \(its families ball, blob\) and 2"
    with pytest.raises(InputError, match=message):
        model(x, t, np.array([0, 3]))


@pytest.mark.parametrize("tiny_run", ["unet3d"], indirect=True)
def test_an_unconditional_network_refuses_a_label(exported):
    model = OnnxModel.load(exported.onnx, threads=1)
    x = np.zeros((1, model.grid.num_verts, 4), np.float32)
    with pytest.raises(InputError, match="trained without families, so it takes no label"):
        model(x, np.array([10]), np.array([0]))


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_the_runtime_samples_a_family_as_torch_does(exported_families):
    states = {}
    for guidance in (1.0, 2.0):
        config = SampleConfig(**SAMPLING, guidance=guidance)
        ours = OnnxModel.load(exported_families.onnx, threads=1).pipeline(config)
        theirs = from_run(exported_families.run, config, device="cpu")
        pairs = zip(
            ours.generate(SEEDS, family="blob"),
            theirs.generate(SEEDS, family="blob"),
            strict=True,
        )
        for a, b in pairs:
            assert (a.seed, a.family) == (b.seed, b.family) == (a.seed, "blob")
            np.testing.assert_allclose(a.x, np.asarray(b.x), rtol=0, atol=1e-4)
            assert len(a.mesh.faces) > 0
            assert np.array_equal(np.asarray(a.mesh.faces), np.asarray(b.mesh.faces))
        states[guidance] = ours.states(SEEDS, family="blob")
    # what was compared depends on the guidance and on the family
    assert np.abs(states[2.0] - states[1.0])[..., 1:].max() > 1e-3  # 10x the tolerance
    balls = OnnxModel.load(exported_families.onnx, threads=1).pipeline(SampleConfig(**SAMPLING))
    assert np.abs(balls.states(SEEDS, family="ball") - states[1.0])[..., 1:].max() > 1e-3


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_the_command_line_samples_a_family_with_guidance(exported_families, tmp_path):
    import trimesh

    args = ["--n", "2", "--batch", "2", "--steps", "4", "--sampler", "ddim", "--seed", "3"]
    code, lines = run_main(
        exported_families.onnx, "-o", tmp_path, *args, "--family", "blob", "--guidance", "2"
    )
    assert code == 0 and not [line for line in lines if line.startswith("Error")], lines
    config = SampleConfig(**SAMPLING, guidance=2.0)
    theirs = from_run(exported_families.run, config, device="cpu").generate([3, 4], family="blob")
    for i, sample in enumerate(theirs):
        mesh = trimesh.load(tmp_path / f"sample_{i:04d}.obj", force="mesh", process=False)
        assert len(mesh.faces) > 0
        assert np.array_equal(mesh.faces, np.asarray(sample.mesh.faces))
        np.testing.assert_allclose(mesh.vertices, np.asarray(sample.mesh.verts), atol=1e-3)


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_a_family_is_sampled_without_torch(exported_families, tmp_path):
    args = ["--n", "1", "--steps", "2", "--family", "ball", "--guidance", "2"]
    result = run_without_torch(str(exported_families.onnx), "-o", str(tmp_path), *args)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("1 meshes (0 empty)")


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_an_unknown_family_is_one_line_naming_the_models_families(exported_families, tmp_path):
    out = tmp_path / "out"
    code, lines = run_main(exported_families.onnx, "-o", out, "--steps", "2", "--family", "mug")
    assert (code, lines) == (1, ["Error: --family mug: the model's families are ball, blob"])
    assert not out.exists()
    pipeline = OnnxModel.load(exported_families.onnx, threads=1).pipeline()
    with pytest.raises(FieldError, match="the model's families are ball, blob"):
        pipeline.generate([0], family="mug")


@pytest.mark.parametrize("tiny_run", ["unet3d"], indirect=True)
def test_a_family_for_an_unconditional_model_is_one_line(exported, tmp_path):
    out = tmp_path / "out"
    code, lines = run_main(exported.onnx, "-o", out, "--steps", "2", "--family", "ball")
    assert (code, lines) == (
        1,
        ["Error: --family ball: this model was trained without families; sample it without one"],
    )
    assert not out.exists()


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_a_negative_guidance_is_one_line(exported_families, tmp_path):
    args = ["-o", tmp_path / "out", "--family", "ball", "--guidance", "-1"]
    code, lines = run_main(exported_families.onnx, *args)
    assert (code, lines) == (1, ["Error: --guidance -1.0: must be 0 (unconditional) or more"])
