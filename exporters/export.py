"""``md export``: a trained denoiser to ONNX, checked against torch with onnxruntime.

The graph holds the denoiser alone: inputs ``x`` [B, V, 4] float32 and ``t`` [B] int64 (and,
for a model of families, ``label`` [B] int64), output ``eps`` [B, V, 4] float32, with a
symbolic batch. Everything around it (schedule, sampler, guidance, rounding, refinement,
extraction, clean-up) runs in numpy in :mod:`md_exporters.runtime`, which reads
``model.json`` beside the file.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from md_exporters.model_json import FORMAT_VERSION, fields_sha256
from md_exporters.providers import max_relative_error
from md_exporters.runtime import onnxruntime_errors
from mdcore import __version__
from mdcore.atomic import atomic_write, atomic_write_text
from mdcore.errors import MdError, one_line
from mdcore.records.manifest import sha256_of

#: max relative error of onnxruntime against the float32 torch network that an export
#: accepts, per dtype
TOLERANCE = {"fp32": 1e-4, "fp16": 2e-2}

PARITY_BATCHES = (1, 3)

#: the graph's inputs, in order; ``label`` only in a model of families
GRAPH_INPUTS = ("x", "t", "label")


class ExportError(MdError):
    """An export that cannot be made or that does not compute what torch computes."""


class _AsFloat32(torch.nn.Module):
    """The network run in ``dtype`` behind float32 inputs and outputs (the contract)."""

    def __init__(self, model: torch.nn.Module, dtype: torch.dtype) -> None:
        super().__init__()
        self.model = model.to(dtype)
        self.dtype = dtype

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, label: torch.Tensor | None = None
    ) -> torch.Tensor:
        # no label argument for an unconditional network: a plugin's may not take one
        labels = () if label is None else (label,)
        return self.model(x.to(self.dtype), t, *labels).float()


@dataclass(frozen=True)
class Parity:
    """onnxruntime against torch on fresh random inputs at one batch size."""

    batch: int
    max_rel_error: float


#: what :func:`export_onnx` reports to ``on_stage``, in order
EXPORT_STAGES = ("tracing", "parity check")


def export_onnx(
    run: str | Path,
    out: str | Path,
    *,
    opset: int = 18,
    ema: bool = True,
    dtype: str = "fp32",
    on_stage: Callable[[str], None] | None = None,
) -> tuple[Path, list[Parity]]:
    """Write ``out`` (model.onnx) and ``out``'s ``model.json``; fail if parity misses.

    Nothing is written unless the export passes: the graph goes to a temp file, which is
    checked with onnxruntime before it replaces ``out``.

    :param on_stage: called with each stage's name as it starts (:data:`EXPORT_STAGES`), for
        a progress bar: the export takes seconds to tens of seconds.
    :returns: the model.json path and the parity figures.
    """
    from mdcore.train.checkpoint import load_checkpoint

    stage = on_stage or (lambda name: None)

    if dtype not in TOLERANCE:
        raise ExportError(f"--dtype {dtype!r}: use fp32 or fp16")
    out = Path(out)
    if out.suffix != ".onnx":
        raise ExportError(f"-o {out}: the file name must end in .onnx")
    checkpoint = load_checkpoint(run, "cpu", ema=ema)
    reference = checkpoint.model
    model = reference
    if dtype == "fp16":
        # a copy: the float32 network stays the reference that parity is measured against
        model = _AsFloat32(copy.deepcopy(reference), torch.float16)
    num_verts = checkpoint.grid.num_verts
    num_classes = len(checkpoint.config.families)
    parity: list[Parity] = []

    def export_and_check(tmp: Path) -> None:
        stage(EXPORT_STAGES[0])
        _export(model, num_verts, tmp, opset, num_classes)
        stage(EXPORT_STAGES[1])
        parity.extend(check_parity(reference, tmp, num_verts, dtype, num_classes))
        _require_parity(parity, dtype)

    atomic_write(out, export_and_check)
    meta_path = model_json_path(out)
    meta = _model_json(checkpoint, out, ema=ema, dtype=dtype, opset=opset, parity=parity)
    atomic_write_text(meta_path, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return meta_path, parity


def model_json_path(onnx_path: str | Path) -> Path:
    """``model.onnx`` -> ``model.json`` beside it."""
    return Path(onnx_path).with_suffix(".json")


def _model_json(checkpoint, out: Path, *, ema: bool, dtype: str, opset: int, parity) -> dict:
    config = checkpoint.config
    grid = checkpoint.grid
    meta = {
        "format_version": FORMAT_VERSION,
        "md_version": __version__,
        "grid": {"name": grid.name, "resolution": grid.resolution},
        "deform_scale": config.deform_scale,
        "schedule": config.schedule,
        "denoiser": {"name": config.denoiser, "preset": config.preset, "config": config.model},
        "weights": "ema" if ema else "model",
        "step": config.step,
        "dtype": dtype,
        "opset": opset,
        "sha256": sha256_of(out),
        "parity": [{"batch": p.batch, "max_rel_error": p.max_rel_error} for p in parity],
    }
    if config.families:  # left out otherwise: an unconditional export's file is as it was
        meta["families"] = list(config.families)
    return {**meta, "fields_sha256": fields_sha256(meta)}


def _require_parity(parity: Sequence[Parity], dtype: str) -> None:
    worst = max(p.max_rel_error for p in parity)
    if not worst <= TOLERANCE[dtype]:  # also catches NaN
        figures = ", ".join(f"batch {p.batch}: {p.max_rel_error:.2e}" for p in parity)
        raise ExportError(
            f"the exported model disagrees with torch ({figures}; limit "
            f"{TOLERANCE[dtype]:.0e}); nothing was written"
        )


def _example(
    batch: int, num_verts: int, seed: int, num_classes: int = 0
) -> tuple[torch.Tensor, ...]:
    """Seeded inputs of the graph: x [B, V, 4], t [B], and for a model of ``num_classes``
    families label [B]: row 0 a family, the last row (where B > 1) the null label
    ``num_classes``, so that parity covers both; the rest either."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, num_verts, 4, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    if not num_classes:
        return x, t
    label = torch.randint(0, num_classes + 1, (batch,), generator=g)
    label[0] = int(torch.randint(0, num_classes, (), generator=g))
    if batch > 1:
        label[-1] = num_classes
    return x, t, label


def _upsample_by_copies(input, output_size=None, scale_factors=None):
    """aten.upsample_nearest*d.vec as copies instead of ONNX Resize: onnxruntime's CPU Resize
    took 5% of the small U-Net's time at R=32, about 3x what the copies take. One axis at a
    time, [B, C, D, H, W] -> [B, C, D, 1, H, W] -> [B, C, D, s, H, W] -> [B, C, sD, H, W]: the
    Expands stay 6-D (OpenVINO computed the 8-D Expand of all three axes at once as NaN in
    the U-Net's graph). Non-integer factors keep Resize."""
    from onnxscript import opset18 as op
    from onnxscript.function_libs.torch_lib.ops.nn import aten_upsample_nearestnd_vec

    if scale_factors is None or any(float(f) != int(f) or f < 1 for f in scale_factors):
        return aten_upsample_nearestnd_vec(input, output_size, scale_factors)
    h = input
    for i, factor in enumerate(int(f) for f in scale_factors):
        axis = 2 + i
        block = [1] * (axis + 1) + [factor] + [1] * (len(scale_factors) - 1 - i)
        copies = op.Expand(
            op.Unsqueeze(h, op.Constant(value_ints=[axis + 1])), op.Constant(value_ints=block)
        )
        grown = op.Mul(op.Shape(h, start=axis, end=axis + 1), op.Constant(value_ints=[factor]))
        h = op.Reshape(
            copies,
            op.Concat(op.Shape(h, start=0, end=axis), grown, op.Shape(h, start=axis + 1), axis=0),
        )
    return h


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's own chatter (deprecations inside torch, 'torchvision is not
    installed'): nothing a user of md export can act on."""
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        exporter_log.setLevel(level)


def _export(
    model: torch.nn.Module, num_verts: int, path: Path, opset: int, num_classes: int = 0
) -> None:
    # The dynamo exporter: the TorchScript one silently miscompiles the GNN's index_add.
    batch = torch.export.Dim("batch", min=1)
    example = _example(2, num_verts, 0, num_classes)
    names = list(GRAPH_INPUTS[: len(example)])
    with _quiet_exporter():
        program = torch.onnx.export(
            model,
            example,
            dynamo=True,
            input_names=names,
            output_names=["eps"],
            dynamic_shapes={name: {0: batch} for name in names},
            opset_version=opset,
            external_data=False,
            custom_translation_table={torch.ops.aten.upsample_nearest3d.vec: _upsample_by_copies},
            verbose=False,
        )
        program.save(str(path), external_data=False)


def check_parity(
    reference: torch.nn.Module,
    path: Path,
    num_verts: int,
    dtype: str = "fp32",
    num_classes: int = 0,
) -> list[Parity]:
    """Max relative error ``max|ort - torch| / max|torch|`` at each of ``PARITY_BATCHES``,
    against the float32 ``reference``, with labels of families and the null label for a
    model of ``num_classes`` families (:func:`_example`); an onnxruntime that cannot run the
    graph is an :class:`ExportError` naming the node."""
    import onnxruntime as ort

    figures = []
    try:
        options = ort.SessionOptions()
        options.log_severity_level = 4  # a failing node is reported below, once
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        for i, batch in enumerate(PARITY_BATCHES):
            inputs = _example(batch, num_verts, 100 + i, num_classes)
            with torch.no_grad():
                expected = reference(*inputs).numpy()
            names = GRAPH_INPUTS[: len(inputs)]
            feeds = {name: value.numpy() for name, value in zip(names, inputs, strict=True)}
            got = session.run(["eps"], feeds)[0]
            figures.append(Parity(batch, max_relative_error(got, expected)))
    except onnxruntime_errors() as exc:
        raise ExportError(
            f"onnxruntime (CPU) cannot run the {dtype} export: {one_line(exc, 300)}; "
            + ("export fp32 (the default)" if dtype != "fp32" else "report this as a bug")
        ) from None
    return figures
