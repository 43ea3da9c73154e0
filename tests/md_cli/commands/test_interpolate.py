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


# the frames in between start on the arc between the seeds' noises -----------------------


def arc(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """The textbook slerp, written here apart from md's: the point at ``w`` of the great
    circle arc from ``a`` to ``b`` (the angle taken between the flattened arrays), in float64."""
    a64, b64 = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    theta = np.arccos(a64 @ b64 / (np.linalg.norm(a64) * np.linalg.norm(b64)))
    mixed = (np.sin((1 - w) * theta) * a64 + np.sin(w * theta) * b64) / np.sin(theta)
    return mixed.reshape(a.shape)


def test_frame_noises_are_the_arc_and_keep_the_seeds_norm():
    """The starting noises of every frame, both passes, are the test's own slerp of the
    seeds' noises, so they keep the noise's norm (~sqrt(4V)); the straight line between two
    independent draws dips to ~1/sqrt(2) of it halfway, where the model saw no input."""
    from mdcore.diffusion.generation import seeded_noise
    from mdcore.diffusion.interpolation import frame_noises

    weights = np.linspace(0.0, 1.0, 5)
    x_T, x_R = frame_noises((2, 6), weights, 500)
    ends = seeded_noise((2, 6), 500)[:2]
    for frames, (a, b) in zip((x_T, x_R), ends, strict=True):
        for w, frame in zip(weights, frames, strict=True):
            np.testing.assert_allclose(frame, arc(a, b, w), rtol=0, atol=1e-5)
        norms = np.linalg.norm(frames.reshape(len(weights), -1), axis=1)
        np.testing.assert_allclose(norms, np.sqrt(500 * 4), rtol=0.05)
        np.testing.assert_allclose(norms[1:-1], np.linalg.norm(a), rtol=0.03)


def test_the_middle_frame_is_the_sample_of_the_slerped_noise(cli, tiny_unet_run, tmp_path):
    """md interpolate --frames 3: frame 1 (weight 1/2) is the run's sample from the test's own
    slerp of the two seeds' noises, halfway, drawing from the nearer seed's stream (the
    second: weight 1/2 is not below 1/2); the ends are md sample's (the test above). A frame
    from the straight line between the noises comes out another shape."""
    from mdcore.diffusion.generation import sample_grids, seeded_noise
    from tests.runs import run_pipeline

    out, run = tmp_path / "three", str(tiny_unet_run)
    args = ("--seeds", "2", "6", "--frames", "3", "--steps", "3", "-o", str(out))
    invoke(cli, "interpolate", run, *args)
    pipeline = run_pipeline(tiny_unet_run, steps=3)  # md interpolate's defaults, 3 steps
    grid = pipeline.grid
    (a_T, b_T), _, _ = seeded_noise((2, 6), grid.num_verts)
    halfway = arc(a_T, b_T, 0.5).astype(np.float32)[None]
    # slerp keeps the norm: what the model gets is noise of its usual size
    assert np.linalg.norm(halfway) == pytest.approx(np.linalg.norm(a_T), rel=0.05)
    _, _, streams = seeded_noise([6], grid.num_verts)
    x = sample_grids(
        pipeline.predictor,
        pipeline.sampler,
        pipeline.predictor.asarray(halfway),
        hull=grid.hull_vertices(),
        generator=streams,
    )
    want = pipeline.predictor.numpy(x)[0]
    got = state(out / "frame_0001.safetensors").numpy()
    np.testing.assert_array_equal(got[:, 0], want[:, 0])  # the signs, ±1
    # the record holds offsets in float16: within its rounding (4.9e-4 below 1)
    np.testing.assert_allclose(got[:, 1:], want[:, 1:], rtol=0, atol=1e-3)
    assert not np.array_equal(got, state(out / "frame_0000.safetensors").numpy())
