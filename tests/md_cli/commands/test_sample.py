"""md sample: files out, determinism, empty samples, third-party samplers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore import get
from mdcore.records.record import load_record, record_to_mesh
from tests.conftest import run_md


@pytest.fixture(scope="module")
def cli():
    return build_cli()


def sample(cli, run, out, *args):
    result = CliRunner().invoke(
        cli, ["sample", str(run), "--out", str(out), "--device", "cpu", *args]
    )
    assert result.exit_code == 0, result.output
    return result


def test_sample_writes_meshes_records_preview_and_a_log(cli, tiny_unet_run, tmp_path):
    sample(cli, tiny_unet_run, tmp_path, "--n", "3", "--steps", "4", "--batch", "2", "--raw")
    lines = [json.loads(line) for line in (tmp_path / "samples.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == [0, 1, 2]
    assert {line["sampler"] for line in lines} == {"dpm-solver-pp"} and lines[0]["steps"] == 4
    assert (tmp_path / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for line in lines:
        record = load_record(tmp_path / line["record"])
        assert set(record.sdf.unique().tolist()) <= {-1.0, 1.0}
        assert record.grid == "bcc" and record.resolution == 8
        if line["mesh"] is None:
            assert line["faces"] == 0
            continue
        mesh = trimesh.load(tmp_path / line["mesh"], process=False)
        assert len(mesh.faces) == line["faces"] > 0
        # the record is the grid state the (raw) mesh was extracted from
        again = record_to_mesh(record, get("extractor", "marching-tets")())
        assert np.array_equal(np.asarray(mesh.faces), again.faces.numpy())
        # records hold float16 offsets: the re-extracted vertices agree to that precision
        np.testing.assert_allclose(np.asarray(mesh.vertices), again.verts.numpy(), atol=2e-3)


def test_same_seed_same_files(cli, tiny_unet_run, tmp_path):
    common = ("--n", "3", "--steps", "4", "--seed", "7", "--no-preview")
    for name, batch in (("a", "2"), ("b", "2"), ("one-by-one", "1"), ("all-in-one", "3")):
        sample(cli, tiny_unet_run, tmp_path / name, *common, "--batch", batch)
    sample(cli, tiny_unet_run, tmp_path / "ddpm-2", *common, "--batch", "2", "--sampler", "ddpm")
    sample(cli, tiny_unet_run, tmp_path / "ddpm-1", *common, "--batch", "1", "--sampler", "ddpm")
    sample(cli, tiny_unet_run, tmp_path / "other-seed", *common[:4], "--seed", "8", "--no-preview")
    names = sorted(p.name for p in (tmp_path / "a").glob("sample_*"))
    assert len(names) == 6
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    # a sample depends on its seed alone, not on its batch, with refinement (whose
    # replacement noise is drawn) and with a stochastic sampler (up to the convolutions'
    # rounding)
    for first, second in (("a", "one-by-one"), ("a", "all-in-one"), ("ddpm-2", "ddpm-1")):
        for name in (n for n in names if n.endswith(".obj")):
            a = trimesh.load(tmp_path / first / name, process=False)
            c = trimesh.load(tmp_path / second / name, process=False)
            assert np.array_equal(a.faces, c.faces)
            np.testing.assert_allclose(a.vertices, c.vertices, atol=1e-5)
    first = (tmp_path / "a" / names[0]).read_bytes()
    assert first != (tmp_path / "other-seed" / names[0]).read_bytes()


def test_an_empty_sample_is_reported_not_dropped(cli, tiny_unet_run, tmp_path, monkeypatch):
    from mdcore.diffusion import pipeline

    def all_outside(predict, sampler, x_T, **kwargs):
        return torch.cat([torch.ones_like(x_T[..., :1]), torch.zeros_like(x_T[..., 1:])], -1)

    monkeypatch.setattr(pipeline, "sample_grids", all_outside)
    result = sample(cli, tiny_unet_run, tmp_path, "--n", "2", "--steps", "2")
    assert "sample 0 (seed 0) came out empty: no surface" in result.output
    assert "0 meshes, 2 empty" in result.output
    lines = [json.loads(line) for line in (tmp_path / "samples.jsonl").read_text().splitlines()]
    assert [(line["faces"], line["mesh"]) for line in lines] == [(0, None), (0, None)]
    assert len(list(tmp_path.glob("*.safetensors"))) == 2 and not list(tmp_path.glob("*.obj"))


def test_bad_inputs_are_one_line(cli, tmp_path):
    result = CliRunner().invoke(cli, ["sample", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1  # the run is read before the progress bar starts
    assert result.output.startswith(f"Error: {tmp_path / 'config.json'} is missing")
    assert len(result.output.strip().splitlines()) == 1
    (tmp_path / "file").write_text("x")
    result = CliRunner().invoke(cli, ["sample", str(tmp_path), "--out", str(tmp_path / "file")])
    assert result.exit_code == 1 and "is a file" in result.output


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--sampler", "ddpm", "--eta", "0.5"], 1, "--eta 0.5: does not apply to the ddpm sampler"),
        (
            ["--sampler", "euler-maruyama", "--eta", "0"],
            1,
            "--eta 0.0: does not apply to the euler",
        ),
        (["--steps", "0"], 1, "Error: --steps 0: must be an integer in [1, 1000]"),
        (["--batch", "0"], 1, "Error: --batch 0: must be an integer of at least 1"),
        (["--seed", "99999999999999999999"], 2, "is not in the range 0<=x<=4294967295"),
    ],
)
def test_an_option_the_sampling_cannot_take_is_refused_before_any_file(
    cli, tiny_unet_run, tmp_path, args, code, message
):
    out = tmp_path / "o"
    result = CliRunner().invoke(
        cli, ["sample", str(tiny_unet_run), "--out", str(out), "--n", "1", "--steps", "2", *args]
    )
    assert result.exit_code == code and message in result.output, result.output
    assert "Traceback" not in result.output and not out.exists()


def test_a_third_party_sampler_is_usable(tiny_unet_run, example_plugin, tmp_path):
    out = tmp_path / "s"
    result = run_md(
        "sample",
        str(tiny_unet_run),
        "--out",
        str(out),
        "--n",
        "2",
        "--steps",
        "3",
        "--sampler",
        "ddim-trailing",
        "--device",
        "cpu",
        "--no-preview",
        pythonpath=example_plugin,
    )
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    assert {line["sampler"] for line in lines} == {"ddim-trailing"}
    assert any(
        isinstance(trimesh.load(out / line["mesh"]), trimesh.Trimesh)
        for line in lines
        if line["mesh"]
    )


def test_compile_wraps_the_network_once_and_says_so(cli, tiny_unet_run, tmp_path, monkeypatch):
    """--compile runs the network through torch.compile (a stand-in here: a real one needs a
    C++ toolchain), says first that compiling takes minutes, and samples what it would
    without (the stand-in is the network itself)."""
    wrapped = []
    monkeypatch.setattr(torch, "compile", lambda module: wrapped.append(module) or module)
    common = ("--n", "2", "--steps", "3", "--batch", "2", "--no-preview")
    result = sample(cli, tiny_unet_run, tmp_path / "compiled", *common, "--compile")
    assert "torch.compile builds the network in the first steps" in result.output
    assert len(wrapped) == 1 and isinstance(wrapped[0], torch.nn.Module)
    plain = sample(cli, tiny_unet_run, tmp_path / "plain", *common)
    assert "torch.compile" not in plain.output and len(wrapped) == 1
    for name in ("sample_0000.obj", "sample_0001.obj"):
        compiled_mesh = (tmp_path / "compiled" / name).read_bytes()
        assert compiled_mesh == (tmp_path / "plain" / name).read_bytes()


def interrupt_at_batch(monkeypatch, stop: int) -> None:
    """Ctrl-C as batch ``stop`` (0-based) finishes its denoising: the batches before are whole."""
    from mdcore.diffusion.pipeline import Pipeline

    finish = Pipeline._finish
    batches = []

    def finish_or_stop(self, x, seeds):
        batches.append(len(x))
        if len(batches) > stop:
            raise KeyboardInterrupt
        return finish(self, x, seeds)

    monkeypatch.setattr(Pipeline, "_finish", finish_or_stop)


def lines_of(out):
    lines = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "seconds"} for line in lines]


def test_ctrl_c_keeps_the_finished_samples_and_resume_makes_the_rest(
    cli, tiny_unet_run, tmp_path, monkeypatch
):
    common = ["--n", "5", "--batch", "2", "--steps", "3", "--seed", "4", "--no-preview"]
    sample(cli, tiny_unet_run, tmp_path / "whole", *common)
    with monkeypatch.context() as patch:
        interrupt_at_batch(patch, 2)
        args = ["sample", str(tiny_unet_run), "--out", str(tmp_path / "cut"), "--device", "cpu"]
        result = CliRunner().invoke(cli, [*args, *common])
    assert result.exit_code == 130
    assert "md sample: interrupted; 4 of 5 are whole in" in result.output
    assert [line["index"] for line in lines_of(tmp_path / "cut")] == [0, 1, 2, 3]
    assert not list((tmp_path / "cut").glob("sample_0004.*"))
    resumed = sample(cli, tiny_unet_run, tmp_path / "cut", *common, "--resume")
    assert "(4 from an earlier run)" in resumed.output
    assert lines_of(tmp_path / "cut") == lines_of(tmp_path / "whole")
    names = sorted(p.name for p in (tmp_path / "whole").glob("sample_*"))
    assert len(names) == 10 and names == sorted(p.name for p in (tmp_path / "cut").glob("sample_*"))
    for name in names:  # a sample depends on its seed alone: the resumed ones are the same files
        assert (tmp_path / "cut" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


def test_resume_remakes_a_sample_whose_files_or_line_a_kill_cut(cli, tiny_unet_run, tmp_path):
    common = ["--n", "3", "--batch", "3", "--steps", "2", "--no-preview"]
    sample(cli, tiny_unet_run, tmp_path, *common)
    log = tmp_path / "samples.jsonl"
    first, second, third = log.read_text().splitlines()
    log.write_text(f"{first}\n{third}\n{second[:25]}")  # out of order, the last line cut
    (tmp_path / "sample_0000.safetensors").unlink()
    before = (tmp_path / "sample_0002.obj").read_bytes()
    result = sample(cli, tiny_unet_run, tmp_path, *common, "--resume")
    assert "(1 from an earlier run)" in result.output  # sample 2: its line and files are whole
    assert [line["index"] for line in lines_of(tmp_path)] == [0, 1, 2]
    assert (tmp_path / "sample_0000.safetensors").is_file()
    assert (tmp_path / "sample_0002.obj").read_bytes() == before


def test_resume_with_other_settings_or_seeds_is_one_line(cli, tiny_unet_run, tmp_path):
    sample(cli, tiny_unet_run, tmp_path, "--n", "2", "--steps", "2", "--no-preview")
    for args, made in (
        (["--steps", "3"], "sampler dpm-solver-pp, steps 2, refine False, seed 0"),
        (["--steps", "2", "--seed", "7"], "sampler dpm-solver-pp, steps 2, refine False, seed 0"),
    ):
        result = CliRunner().invoke(
            cli, ["sample", str(tiny_unet_run), "-o", str(tmp_path), "--resume", "--n", "2", *args]
        )
        assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
        assert f"--resume: {tmp_path} holds sample 0 of {made}" in result.output


def test_a_second_writer_into_one_out_is_refused_naming_the_first(cli, tiny_unet_run, tmp_path):
    import os

    from mdcore.folder_lock import hold

    with hold(tmp_path / "out", "md sample"):  # what a running md sample holds
        result = CliRunner().invoke(
            cli, ["sample", str(tiny_unet_run), "-o", str(tmp_path / "out"), "--n", "1"]
        )
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {tmp_path / 'out'} is being written by another md (pid {os.getpid()}, md "
        "sample); wait for it to end, or give another folder\n"
    )
    assert not (tmp_path / "out" / "samples.jsonl").exists()


def test_a_batch_the_machine_cannot_hold_is_one_line_before_any_sample(
    cli, tiny_unet_run, tmp_path, monkeypatch
):
    import mdcore.diffusion.torch_pipeline as torch_pipeline
    from mdcore.diffusion.torch_pipeline import from_run

    pipeline = from_run(tiny_unet_run)
    shape = pipeline.predictor._live_bytes_a_shape(pipeline.grid.num_verts)
    monkeypatch.setattr(torch_pipeline, "host_free_bytes", lambda: 3 * shape)
    result = CliRunner().invoke(
        cli,
        ["sample", str(tiny_unet_run), "--out", str(tmp_path / "big"), "--device", "cpu"]
        + ["--n", "8", "--batch", "8", "--steps", "2"],
    )
    assert result.exit_code == 1
    line = result.output.splitlines()[-1]  # after the progress bar's 0%
    assert line.startswith("Error: --batch 8: one network call on 8 shapes needs at least")
    assert line.endswith("the CPU has free; at most 3")
    assert (tmp_path / "big" / "samples.jsonl").read_text() == ""
    assert not list((tmp_path / "big").rglob("*.obj"))
    # the batch a call runs is what its seeds fill: --n 3 fits whatever --batch says
    sample(cli, tiny_unet_run, tmp_path / "small", "--n", "3", "--batch", "8", "--steps", "2")
    assert len((tmp_path / "small" / "samples.jsonl").read_text().splitlines()) == 3


def test_a_family_is_sampled_as_asked_and_recorded(cli, tiny_family_run, tmp_path):
    common = ("--n", "2", "--steps", "4", "--no-preview", "--raw")
    sample(cli, tiny_family_run, tmp_path / "none", *common)
    sample(cli, tiny_family_run, tmp_path / "blob", *common, "--family", "blob", "--guidance", "2")
    lines = [
        json.loads(line)
        for line in (tmp_path / "blob" / "samples.jsonl").read_text().split("\n")
        if line
    ]
    assert [(line["family"], line["guidance"]) for line in lines] == [("blob", 2.0)] * 2
    none = (tmp_path / "none" / "samples.jsonl").read_text()
    assert "family" not in none and "guidance" not in none
    blob = load_record(tmp_path / "blob" / lines[0]["record"]).deform
    assert (blob - load_record(tmp_path / "none" / lines[0]["record"]).deform).abs().max() > 1e-3


def test_a_family_the_model_lacks_is_one_line_before_any_file(
    cli, tiny_family_run, tiny_unet_run, tmp_path
):
    for run, family, said in (
        (tiny_family_run, "chair", "the model's families are ball, blob"),
        (tiny_unet_run, "ball", "trained without families"),
    ):
        result = CliRunner().invoke(
            cli, ["sample", str(run), "--out", str(tmp_path / "o"), "--family", family]
        )
        assert result.exit_code != 0 and said in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
