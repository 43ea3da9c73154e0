"""The runtime against the torch network it was exported from, through the runtime's own code
path: eps as the pipeline calls :class:`OnnxModel` (and its predictor), and the unrounded
offsets of refined sample sets against md sample's torch pipeline.

The meshes of tests/md_exporters/test_runtime.py come from a tiny run whose eps hardly depends
on t, compared after the SDFs are rounded, so a timestep off by one passes there. Here every
comparison is unrounded and relative, and each test also shows that torch at the neighbouring
timesteps lands far outside the bound, so the bound would see an off-by-one t. Measured (CPU):
eps within 1e-6 and 7.6e-4 apart at t = 998 and 999 (the bundled model's closest neighbours);
refined offsets within 8e-6 and 3e-2 apart with t + 1 at every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from md_exporters.export import TOLERANCE
from md_exporters.runtime import OnnxModel
from md_models import bundled_onnx, bundled_run
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.pipeline import Pipeline
from mdcore.diffusion.torch_pipeline import from_run
from mdcore.train.checkpoint import load_checkpoint

#: ||runtime - torch|| / ||torch|| allowed: the export's own parity bound for float32
BOUND = TOLERANCE["fp32"]
#: the ends of the schedule (T = 1000) and between; 999 is where DDPM sampling starts
TIMESTEPS = (0, 1, 500, 998, 999)
#: deterministic DDIM, both passes (refinement regenerates the offsets), one batch of 2
SAMPLING = SampleConfig(sampler="ddim", steps=4, options={"eta": 0.0}, refine=True, batch=2)
SEEDS = (3, 4)


def relative(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


def torch_eps(network: torch.nn.Module, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return network(torch.from_numpy(x), torch.from_numpy(t)).numpy()


def test_the_runtime_predicts_the_bundled_network_eps_at_every_timestep():
    assert_eps_parity(bundled_run(), bundled_onnx())


@pytest.mark.parametrize("tiny_run", ["unet3d"], indirect=True)  # the suite's export of it
def test_the_runtime_predicts_a_tiny_network_eps_at_every_timestep(exported):
    # a fresh export of today's code (the bundled one was exported once); its eps is ~1e-3
    # but still moves by 2% or more between neighbouring timesteps
    assert_eps_parity(exported.run, exported.onnx)


def assert_eps_parity(run: Path, onnx: Path) -> None:
    """eps of the export ``onnx`` as the pipeline calls it against ``run``'s EMA network."""
    network = load_checkpoint(run).model
    runtime = OnnxModel.load(onnx)  # as md sample and the runtime's command load it
    # the predictor the generation loop calls (what a refused output names the step of)
    predictor = runtime.pipeline(SAMPLING).predictor
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, runtime.grid.num_verts, 4)).astype(np.float32)
    for step in TIMESTEPS:
        # torch at t - 1, t and t + 1 in one call (rows are independent; a batch of one runs
        # 3x slower than of two or three on the CPU)
        labels = np.array([step - 1, step, step + 1], dtype=np.int64)
        before, want, after = torch_eps(network, np.repeat(x[:1], 3, axis=0), labels)[:, None]
        for other in (before, after):  # what a runtime off by one would feed
            assert relative(other, want) > 5 * BOUND, step
        t = labels[1:2]
        for call in (runtime, predictor):
            assert relative(call(x[:1], t), want) <= BOUND, step
    # a batch of two, one label for both (as the generation loop passes), and a label per
    # row: each row is its own timestep's, in order
    for t in ([TIMESTEPS[2]] * 2, [TIMESTEPS[0], TIMESTEPS[-1]]):
        t = np.array(t, dtype=np.int64)
        want = torch_eps(network, x, t)
        for call in (runtime, predictor):
            assert relative(call(x, t), want) <= BOUND, t


@dataclass(frozen=True)
class ShiftedT:
    """A predictor fed t + ``by``: what a runtime off by one would compute, in torch."""

    predictor: object
    by: int

    def __call__(self, x, t, label=None):
        labels = () if label is None else (label,)
        return self.predictor(x, t + self.by, *labels)

    def asarray(self, values):
        return self.predictor.asarray(values)

    def numpy(self, values):
        return self.predictor.numpy(values)


def test_the_runtime_samples_the_refined_offsets_md_sample_samples():
    # the bundled model, whose eps is O(1): a tiny run's, ~1e-3, moves its refined offsets by
    # 3e-5 of them when t is off by one, inside the bound
    run, onnx = bundled_run(), bundled_onnx()
    torch_pipeline = from_run(run, SAMPLING, device="cpu")  # md sample's, in torch
    # the grid states of the sample sets (what generate() extracts the meshes of)
    ours = OnnxModel.load(onnx).pipeline(SAMPLING).states(SEEDS)
    theirs = torch_pipeline.states(SEEDS)
    # the first pass ended alike: refinement held the same rounded SDFs
    assert np.array_equal(ours[..., 0], theirs[..., 0])
    # the offsets refinement regenerated, unrounded
    assert relative(ours[..., 1:], theirs[..., 1:]) <= BOUND
    # torch fed t + 1 at every step lands far outside the bound
    p = torch_pipeline
    shifted = Pipeline(
        ShiftedT(p.predictor, 1), p.sampler, p.extractor, p.grid, deform_scale=p.deform_scale,
        config=p.config,
    )  # fmt: skip
    off_by_one = shifted.states(SEEDS)
    assert relative(off_by_one[..., 1:], theirs[..., 1:]) > 10 * BOUND


def test_the_runtime_takes_float64_states_and_int32_timesteps_as_the_graph_wants():
    """A caller's float64 x and int32 t are cast to what the graph declares, giving the eps
    of float32 and int64 inputs (onnxruntime refuses other input types)."""
    model = OnnxModel.load(bundled_onnx())
    x = np.random.default_rng(3).standard_normal((2, model.grid.num_verts, 4))
    t = np.array([0, 999])
    np.testing.assert_array_equal(
        model(x, t.astype(np.int32)), model(x.astype(np.float32), t.astype(np.int64))
    )
