"""The torch-free runtime: sample meshes from an exported denoiser with numpy + onnxruntime.

Needs numpy, scipy, onnxruntime and trimesh, not torch: the grid, the schedule, the sampler
steps, the generation loop (rounding and refinement included), marching tets and clean-up are
the same modules the torch pipeline uses (their torch-free halves), so both compute the same
shapes. ``python -m md_exporters.runtime model.onnx --n 4 --out DIR`` is its command line.

Embedding it::

    from md_exporters.runtime import OnnxModel, write_meshes
    from mdcore.diffusion.config import SampleConfig

    pipeline = OnnxModel.load("model.onnx", threads=4).pipeline(SampleConfig(steps=50))
    samples = list(pipeline.generate(range(4)))  # sample i from seed i; .mesh, .x (numpy)
    write_meshes(samples, "out")  # out/sample_0000.obj ...
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mdcore import registry as mdcore_registry
from mdcore.diffusion.config import MAX_SEED, SampleConfig
from mdcore.diffusion.pipeline import Pipeline, Sample
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from mdcore.geometry.marching_tets_numpy import NumpyMarchingTets
from mdcore.geometry.tetgrid import TetGrid
from mdcore.records.manifest import sha256_of

#: the model.json format this runtime reads
FORMAT_VERSION = 1


class ModelFileError(MdError):
    """A model file the runtime cannot use, named with the fix."""


class InputError(MdError):
    """Arrays or options the model cannot take."""


def onnxruntime_errors() -> tuple[type[Exception], ...]:
    """What onnxruntime raises for a graph it cannot load or run (its own classes, which
    derive from Exception alone)."""
    from onnxruntime.capi import onnxruntime_pybind11_state as state

    names = ("Fail", "InvalidArgument", "InvalidGraph", "InvalidProtobuf", "NoSuchFile")
    names += ("NotImplemented", "RuntimeException")
    return tuple(getattr(state, name) for name in names if hasattr(state, name))


def read_model_json(onnx_path: Path) -> dict[str, Any]:
    """model.json beside ``onnx_path``, checked: present, this format, matching sha256."""
    meta_path = onnx_path.with_suffix(".json")
    if not onnx_path.is_file():
        raise ModelFileError(f"{onnx_path}: no such model file")
    if not meta_path.is_file():
        raise ModelFileError(
            f"{onnx_path} has no {meta_path.name} beside it; md export writes both, copy them "
            "together"
        )
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{meta_path}: not JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        found = meta.get("format_version") if isinstance(meta, dict) else None
        raise ModelFileError(
            f"{meta_path}: format version {found!r}, but this runtime reads version "
            f"{FORMAT_VERSION}; re-export with this md (md export RUN -o {onnx_path.name})"
        )
    for key in ("grid", "schedule", "sha256", "deform_scale"):
        if key not in meta:
            raise ModelFileError(f"{meta_path}: missing {key!r}; re-export the model")
    actual = sha256_of(onnx_path)
    if actual != meta["sha256"]:
        raise ModelFileError(
            f"{onnx_path}: sha256 {actual[:12]}... does not match {meta_path.name} "
            f"({meta['sha256'][:12]}...); the model file was changed or belongs to another export"
        )
    return meta


@dataclass(eq=False)
class OnnxModel:
    """An exported denoiser with its grid and schedule; it is a generation pipeline's
    predictor (:class:`mdcore.diffusion.pipeline.Predictor`), numpy in and out."""

    path: Path
    session: Any
    meta: dict[str, Any]
    grid: TetGrid
    schedule: NoiseSchedule
    registry: Any = field(repr=False)

    @classmethod
    def load(cls, path: str | Path, *, threads: int | None = None) -> OnnxModel:
        import onnxruntime as ort

        path = Path(path)
        meta = read_model_json(path)
        registry = mdcore_registry.default()  # the built-ins register without torch
        grid_meta = meta["grid"]
        grid = registry.get("grid", grid_meta["name"])(resolution=int(grid_meta["resolution"]))
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        # Idle workers sleep instead of spinning: on a 2-core machine shared with other work
        # (the app, numpy between denoiser calls) spinning took ~10% of a call's time away.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            session = ort.InferenceSession(
                str(path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except onnxruntime_errors() as exc:
            raise ModelFileError(
                f"{path}: onnxruntime cannot load it ({' '.join(str(exc).split())[:200]}); "
                "re-export it with md export"
            ) from None
        schedule = NoiseSchedule.from_dict(meta["schedule"], path.with_suffix(".json"))
        return cls(path, session, meta, grid, schedule, registry)

    def __call__(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The denoiser: x [B, V, 4] float32, t [B] int64 -> eps [B, V, 4] float32."""
        x, t = np.asarray(x), np.asarray(t)
        expected = (self.grid.num_verts, 4)
        if x.ndim != 3 or tuple(x.shape[1:]) != expected or t.shape != (x.shape[0],):
            raise InputError(
                f"the model takes x [B, {expected[0]}, 4] and t [B]; got x {list(x.shape)} "
                f"and t {list(t.shape)}"
            )
        x = np.ascontiguousarray(x, dtype=np.float32)
        return self.session.run(["eps"], {"x": x, "t": t.astype(np.int64)})[0]

    def asarray(self, values: np.ndarray) -> np.ndarray:
        return values

    def numpy(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values)

    def pipeline(self, config: SampleConfig | None = None) -> Pipeline:
        """The generation pipeline of this export: the sampler ``config`` names (``auto``:
        the registered samplers' first choice) and marching tets in numpy, on the CPU."""
        config = config or SampleConfig()
        name = self.registry.pick("sampler", config.sampler, "cpu")
        return Pipeline.create(
            self,
            self.grid,
            self.schedule,
            sampler=(name, self.registry.get("sampler", name)),
            extractor=NumpyMarchingTets(),
            deform_scale=float(self.meta["deform_scale"]),
            config=config,
            about={"run": str(self.path), "step": self.meta["step"]},
        )


def write_meshes(samples: Iterable[Sample], out: str | Path, fmt: str = "obj") -> list[Path]:
    """Write each sample's mesh, unless empty, as ``out/sample_XXXX.<fmt>`` (its index)."""
    from mdcore.geometry.mesh_io import save_mesh

    check_out(out)
    return [
        save_mesh(s.mesh, Path(out) / f"sample_{s.index:04d}.{fmt}")
        for s in samples
        if not s.mesh.is_empty
    ]


def check_out(out: str | Path) -> None:
    """:raises InputError: ``out`` is a file, not a folder for the meshes."""
    if Path(out).exists() and not Path(out).is_dir():
        raise InputError(f"--out {out} is a file; give a folder")


def _seed(text: str) -> int:
    value = int(text)
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{value}: must be in 0..{MAX_SEED}")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: must be at least 1")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    defaults = SampleConfig()
    parser = argparse.ArgumentParser(
        prog="python -m md_exporters.runtime",
        description="Sample meshes from an exported md denoiser (numpy + onnxruntime, no torch).",
        epilog="example: python -m md_exporters.runtime model.onnx --n 4 --out samples",
    )
    parser.add_argument("model", type=Path, help="model.onnx (model.json beside it)")
    parser.add_argument("--n", type=_positive, default=4, help="meshes to sample (default: 4)")
    parser.add_argument("--out", "-o", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--sampler",
        default=defaults.sampler,
        help="a registered sampler: ddim, ddpm, euler-maruyama (default: auto, the first choice)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=defaults.steps,
        help=f"sampler steps (default: {defaults.steps})",
    )
    parser.add_argument(
        "--seed", type=_seed, default=0, help="sample i starts from seed SEED + i (default: 0)"
    )
    parser.add_argument(
        "--batch",
        type=_positive,
        default=defaults.batch,
        help=f"samples per network call (default: {defaults.batch})",
    )
    parser.add_argument(
        "--threads",
        type=_positive,
        default=None,
        help="onnxruntime threads (default: its own choice)",
    )
    parser.add_argument(
        "--no-refine", action="store_true", help="keep the first pass's offsets (no second pass)"
    )
    parser.add_argument("--raw", action="store_true", help="no small-part removal or smoothing")
    parser.add_argument(
        "--overwrite", action="store_true", help="write into an --out that holds sample_* meshes"
    )
    parser.add_argument(
        "--format", default="obj", choices=("obj", "ply", "glb"), help="(default: obj)"
    )
    args = parser.parse_args(argv)
    from tqdm import tqdm  # the command line's bar: an app calling OnnxModel needs no tqdm

    try:
        began = time.perf_counter()
        check_out(args.out)  # before the sampling, whose work a bad --out would waste
        if not args.overwrite and any(args.out.glob("sample_*")):
            raise InputError(
                f"--out {args.out} already holds sample_* meshes; give another --out, or "
                "--overwrite to write over them"
            )
        config = dataclasses.replace(
            defaults,
            sampler=args.sampler,
            steps=args.steps,
            batch=args.batch,
            refine=not args.no_refine,
            cleanup=defaults.cleanup if not args.raw else None,
        )
        pipeline = OnnxModel.load(args.model, threads=args.threads).pipeline(config)
        with tqdm(total=pipeline.total_steps(args.n), desc="sample", unit="step") as bar:
            samples = list(
                pipeline.generate(range(args.seed, args.seed + args.n), on_step=bar.update)
            )
        written = write_meshes(samples, args.out, args.format)
    except FieldError as exc:
        flag = "--" + exc.field.replace("_", "-")
        known = flag in parser._option_string_actions
        print(f"Error: {f'{flag} {exc.value}: {exc.problem}' if known else exc}", file=sys.stderr)
        return 1
    except MdError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 1
    empty = len(samples) - len(written)
    print(
        f"{len(written)} meshes ({empty} empty) in {time.perf_counter() - began:.1f} s "
        f"-> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
