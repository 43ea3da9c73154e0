"""md interpolate: frames, strip and log out; the end frames are md sample's shapes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from tests.runs import record_state as state


@pytest.fixture(scope="module")
def cli():
    return build_cli()


def invoke(cli, *args: str, code: int = 0):
    result = CliRunner().invoke(cli, [*args, "--device", "cpu"])
    assert result.exit_code == code, result.output
    return result


def test_interpolate_ends_at_the_md_sample_shapes_of_the_seeds(cli, tiny_unet_run, tmp_path):
    out = tmp_path / "lerp"
    run = str(tiny_unet_run)
    result = invoke(
        cli,
        "interpolate",
        run,
        "--seeds",
        "2",
        "6",
        "--frames",
        "4",
        "--steps",
        "3",
        "-o",
        str(out),
    )
    assert "4 frames (0 empty) between seeds 2 and 6" in result.output
    lines = [json.loads(line) for line in (out / "interpolate.jsonl").read_text().splitlines()]
    assert [line["frame"] for line in lines] == [0, 1, 2, 3]
    assert [round(line["weight"], 6) for line in lines] == [0.0, 0.333333, 0.666667, 1.0]
    assert all(line["seeds"] == [2, 6] and line["faces"] > 0 for line in lines)
    assert (out / "strip.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for seed, frame in ((2, 0), (6, 3)):
        plain = tmp_path / f"seed-{seed}"
        invoke(
            cli,
            "sample",
            run,
            "--seed",
            str(seed),
            "--n",
            "1",
            "--steps",
            "3",
            "-o",
            str(plain),
            "--no-preview",
        )
        assert torch.equal(
            state(out / f"frame_{frame:04d}.safetensors"), state(plain / "sample_0000.safetensors")
        )
        # the same faces; vertices within float32 rounding, since a batch of 4 frames and
        # one of 1 sample reduce in different orders
        lerp = trimesh.load(out / f"frame_{frame:04d}.obj", process=False)
        alone = trimesh.load(plain / "sample_0000.obj", process=False)
        assert np.array_equal(lerp.faces, alone.faces)
        np.testing.assert_allclose(lerp.vertices, alone.vertices, rtol=0, atol=1e-6)
    assert not torch.equal(
        state(out / "frame_0001.safetensors"), state(out / "frame_0000.safetensors")
    )


@pytest.mark.parametrize(
    ("seeds", "error"),
    [
        (["4", "4"], "Error: --seeds 4 4: give two different seeds, the ends\n"),
        (["4"], "Error: --seeds 4: give two different seeds, the ends\n"),
        (["1", "2", "3"], "Error: --seeds 1 2 3: give two different seeds, the ends\n"),
    ],
)
def test_seeds_that_are_not_two_different_ones_are_one_line(cli, tmp_path, seeds, error):
    out = tmp_path / "o"
    result = invoke(cli, "interpolate", str(tmp_path), "--seeds", *seeds, "-o", str(out), code=1)
    assert result.output == error and not out.exists()


def test_frames_beyond_what_strip_png_can_hold_are_one_line_before_any_work(cli, tmp_path):
    """The issue's probe: --frames 100000000 grew to 22.7 GB and was OOM-killed. The strip
    shows every frame, so its size bounds the frames, checked before a weight per frame is
    laid out and before the run loads (tmp_path is no run: that error would come next)."""
    out = tmp_path / "o"
    result = invoke(
        cli, "interpolate", str(tmp_path), "--frames", "100000000", "-o", str(out), code=1
    )
    assert result.output == (
        "Error: --frames 100000000: strip.png would be 16,400,000,004 x 168 px and take about "
        "99,187.2 GB to lay out, over the 150,000,000 pixels a sheet may have; at most 5,444\n"
    )
    assert not out.exists()
    fits = invoke(cli, "interpolate", str(tmp_path), "--frames", "5444", "-o", str(out), code=1)
    assert "--frames" not in fits.output and "strip.png" not in fits.output
    beyond = invoke(cli, "interpolate", str(tmp_path), "--frames", "5445", "-o", str(out), code=1)
    assert beyond.output.startswith("Error: --frames 5445: strip.png would be 892,984 x 168 px")
