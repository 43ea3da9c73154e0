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
    # a model of families (model.json's "families"): pipeline.generate(seeds, family="chair"),
    # guided by SampleConfig(guidance=...)

What it checks (docs/deploy.md): at load, model.json against its schema, its own
``fields_sha256`` and the .onnx's sha256, and the graph's declared inputs against model.json's
grid and families; at every call, the network's output for its shape and for NaN or infinite
values.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from md_exporters.model_json import ExportedGrid, ModelFileError, ModelJson, read_model_json
from md_exporters.openvino_graph import group_norms_as_reductions, upsample_copies_as_resize
from md_exporters.providers import NATIVE, PROVIDERS, check_provider, choose, provider_config
from mdcore import registry as mdcore_registry
from mdcore.diffusion.config import MAX_SEED, SampleConfig
from mdcore.diffusion.pipeline import Pipeline, Sample
from mdcore.diffusion.sampler import Sampler, build_sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError, one_line
from mdcore.geometry.marching_tets_numpy import NumpyMarchingTets
from mdcore.geometry.tetgrid import TetGrid


class InputError(MdError):
    """Arrays or options the model cannot take."""


class ModelOutputError(MdError):
    """A network output the sampler cannot use: not eps [B, V, 4], or NaN or infinite values.

    :ivar path: the model file.
    :ivar problem: what was wrong, e.g. ``NaN (504 of 504 values of eps)``.
    :ivar timestep: the label t of the (first) refused row.
    :ivar step: ``(i, n)``: the call was step i of the sampler's n, where known.
    """

    def __init__(
        self, path: Path, problem: str, timestep: int, step: tuple[int, int] | None = None
    ) -> None:
        at = f"timestep {timestep}"
        if step is not None:
            at = f"step {step[0]} of {step[1]} ({at})"
        super().__init__(
            f"{path}: the network returned {problem} at {at}; "
            "its weights or the export are broken: check that md sample samples the run, and "
            "export it again with md export"
        )
        self.path, self.problem, self.timestep, self.step = path, problem, timestep, step

    def at_step(self, timesteps: Sequence[int]) -> ModelOutputError:
        """The same error naming the step of ``timesteps`` (a sampler's, descending) whose
        label it is; itself if none is."""
        labels = [int(label) for label in timesteps]
        if self.timestep not in labels:
            return self
        step = (labels.index(self.timestep) + 1, len(labels))
        return ModelOutputError(self.path, self.problem, self.timestep, step)


def onnxruntime_errors() -> tuple[type[Exception], ...]:
    """What onnxruntime raises for a graph it cannot load or run (its own classes, which
    derive from Exception alone)."""
    from onnxruntime.capi import onnxruntime_pybind11_state as state

    names = ("Fail", "InvalidArgument", "InvalidGraph", "InvalidProtobuf", "NoSuchFile")
    names += ("NotImplemented", "RuntimeException")
    return tuple(getattr(state, name) for name in names if hasattr(state, name))


def check_graph(
    session: Any,
    onnx_path: Path,
    grid: ExportedGrid,
    num_verts: int,
    families: Sequence[str] = (),
) -> None:
    """The graph's declared inputs and output against md's contract (x [B, V, 4] float32,
    t [B] int64, and label [B] int64 where model.json names ``families`` -> eps float32) and
    V against model.json's grid of ``num_verts`` vertices.

    :raises ModelFileError: one line naming both files and, for V, both counts."""
    inputs = {arg.name: arg for arg in session.get_inputs()}
    outputs = {arg.name: arg for arg in session.get_outputs()}
    x, t, eps = inputs.get("x"), inputs.get("t"), outputs.get("eps")
    if x is None or t is None or eps is None or not set(inputs) <= {"x", "t", "label"}:
        raise ModelFileError(
            f"{onnx_path}: not an md denoiser: it takes {', '.join(inputs)} and returns "
            f"{', '.join(outputs)}, where md's takes x and t and returns eps; export it with "
            "md export"
        )
    kinds = (x.type, t.type, eps.type) == ("tensor(float)", "tensor(int64)", "tensor(float)")
    ranks = len(x.shape) == 3 and len(t.shape) == 1
    if not (kinds and ranks and _fixed(x.shape[2]) in (4, None)):
        raise ModelFileError(
            f"{onnx_path}: not an md denoiser: it takes x {x.type} {x.shape} and t {t.type} "
            f"{t.shape}, where md's takes x float32 [B, V, 4] and t int64 [B]; export it with "
            "md export"
        )
    _check_label_input(inputs.get("label"), onnx_path, families)
    declared = _fixed(x.shape[1])
    if declared is not None and declared != num_verts:
        raise ModelFileError(
            f"{onnx_path} takes x [B, {declared}, 4], a grid of {declared:,} vertices, but "
            f"{onnx_path.with_suffix('.json')} says grid {grid.key}, which has {num_verts:,}; "
            "the two files come from different exports: copy the .onnx and .json of one export "
            "together, or export the run again"
        )


def _check_label_input(label: Any, onnx_path: Path, families: Sequence[str]) -> None:
    """The graph's ``label`` input (None: it has none) against model.json's ``families``: a
    model of families has one, int64 [B]; an unconditional model has none.

    :raises ModelFileError: one line naming both files."""
    meta_path = onnx_path.with_suffix(".json")
    together = (
        "the two files come from different exports: copy the .onnx and .json of one export "
        "together, or export the run again"
    )
    if label is None and families:
        raise ModelFileError(
            f"{meta_path} names the families {', '.join(families)}, but {onnx_path} takes no "
            f"label; {together}"
        )
    if label is not None and not families:
        raise ModelFileError(
            f"{onnx_path} takes a label (a model of families), but {meta_path} names no "
            f"families; {together}"
        )
    if label is not None and (label.type != "tensor(int64)" or len(label.shape) != 1):
        raise ModelFileError(
            f"{onnx_path}: not an md denoiser: it takes label {label.type} {label.shape}, where "
            "md's takes label int64 [B]; export it with md export"
        )


def _fixed(dim: int | str | None) -> int | None:
    """A declared dimension's size; None for a symbolic one (onnxruntime gives its name or
    None)."""
    return dim if isinstance(dim, int) else None


def check_output(path: Path, eps: np.ndarray, x_shape: tuple[int, ...], t: np.ndarray) -> None:
    """:raises ModelOutputError: ``eps`` is not of ``x_shape`` or holds NaN or infinite
    values; named by the label t of the first refused row."""
    if eps.shape != x_shape:
        problem = f"eps {list(eps.shape)} for x {list(x_shape)}"
        raise ModelOutputError(path, problem, int(t[0]))
    finite = np.isfinite(eps)
    if not finite.all():
        bad = ~finite
        row = int(np.flatnonzero(bad.reshape(len(eps), -1).any(axis=1))[0])
        kind = "NaN" if np.isnan(eps).any() else "infinite values"
        problem = f"{kind} ({int(bad.sum()):,} of {eps.size:,} values of eps)"
        raise ModelOutputError(path, problem, int(t[row]))


@dataclass(eq=False)
class OnnxModel:
    """An exported denoiser with its grid and schedule; it is a generation pipeline's
    predictor (:class:`mdcore.diffusion.pipeline.Predictor`), numpy in and out."""

    path: Path
    session: Any
    meta: ModelJson
    grid: TetGrid
    schedule: NoiseSchedule
    registry: Any = field(repr=False)
    #: the execution provider the session runs on (:data:`md_exporters.providers.PROVIDERS`,
    #: or :data:`~md_exporters.providers.NATIVE`'s)
    provider: str = "cpu"

    @classmethod
    def load(
        cls, path: str | Path, *, threads: int | None = None, provider: str = "auto"
    ) -> OnnxModel:
        """The export ``path`` with its model.json, checked (:func:`read_model_json`,
        :func:`check_graph`) before the grid is built.

        :param provider: ``auto`` (the fastest installed provider that computes what the CPU
            provider computes, :func:`md_exporters.providers.choose`), or one by name.
        :raises ModelFileError: naming the file and the fix.
        :raises ProviderError: an unknown or missing provider, naming how to install it."""
        path = Path(path)
        check_provider(provider)
        meta = read_model_json(path)
        registry = mdcore_registry.default()  # the built-ins register without torch
        factory, num_verts = _grid_factory(registry, meta.grid, path.with_suffix(".json"))
        # one session per provider, kept: a trial's is the model's (OpenVINO compiles the
        # graph for seconds when a session is made)
        sessions = {"cpu": _session(path, threads, "cpu")}
        check_graph(sessions["cpu"], path, meta.grid, num_verts, meta.families)

        def make_session(name: str) -> Any:
            if name not in sessions:
                sessions[name] = _session(path, threads, name)
            return sessions[name]

        if provider == "auto":
            provider = choose(meta.sha256, threads, make_session, num_verts, len(meta.families))
        grid = factory(resolution=meta.grid.resolution)
        return cls(path, make_session(provider), meta, grid, meta.schedule, registry, provider)

    @property
    def families(self) -> tuple[str, ...]:
        """The families of the model, in label order (model.json's); empty: unconditional."""
        return self.meta.families

    def __call__(self, x: np.ndarray, t: np.ndarray, label: np.ndarray | None = None) -> np.ndarray:
        """The denoiser: x [B, V, 4] float32, t [B] int64, label [B] int64 -> eps [B, V, 4]
        float32.

        :param label: for a model of families, each row's family (an index into
            :attr:`families`) or ``len(families)``, no family; None: no family for all. An
            unconditional model takes none.
        :raises InputError: x, t or label of another shape, a label out of range, or a label
            for an unconditional model.
        :raises ModelOutputError: eps is not [B, V, 4] or holds NaN or infinite values."""
        x, t = np.asarray(x), np.asarray(t)
        expected = (self.grid.num_verts, 4)
        if x.ndim != 3 or tuple(x.shape[1:]) != expected or t.shape != (x.shape[0],):
            raise InputError(
                f"the model takes x [B, {expected[0]}, 4] and t [B]; got x {list(x.shape)} "
                f"and t {list(t.shape)}"
            )
        x, t = np.ascontiguousarray(x, dtype=np.float32), t.astype(np.int64)
        feeds = {"x": x, "t": t}
        if self.families:
            feeds["label"] = self._labels(label, len(x))
        elif label is not None:
            raise InputError(
                "this model was trained without families, so it takes no label; call it without one"
            )
        try:
            eps = self.session.run(["eps"], feeds)[0]
        except onnxruntime_errors() as exc:
            raise ModelFileError(
                f"{self.path}: onnxruntime cannot run it on x {list(x.shape)} "
                f"({one_line(exc)}); export the run again with md export"
            ) from None
        check_output(self.path, eps, x.shape, t)
        return eps

    def _labels(self, label: np.ndarray | None, batch: int) -> np.ndarray:
        """The graph's ``label`` [batch] int64 of a call's ``label`` (None: no family).

        :raises InputError: not [batch], or a label outside 0..len(families)."""
        none = len(self.families)
        if label is None:
            return np.full(batch, none, dtype=np.int64)
        label = np.asarray(label)
        if label.shape != (batch,):
            raise InputError(
                f"label must hold one family per sample, [{batch}]; got {list(label.shape)}"
            )
        if not np.issubdtype(label.dtype, np.integer) or ((label < 0) | (label > none)).any():
            raise InputError(
                f"label {label.tolist()}: the model's labels are 0..{none - 1} (its families "
                f"{', '.join(self.families)}) and {none} (no family)"
            )
        return label.astype(np.int64)

    def asarray(self, values: np.ndarray) -> np.ndarray:
        return values

    def numpy(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values)

    def pipeline(self, config: SampleConfig | None = None) -> Pipeline:
        """The generation pipeline of this export: the sampler ``config`` names (``auto``:
        the registered samplers' first choice) and marching tets in numpy, on the CPU, with
        the model's families. A refused network output names the sampler step it came at."""
        config = config or SampleConfig()
        name = self.registry.pick("sampler", config.sampler, "cpu")
        factory = self.registry.get("sampler", name)
        sampler = build_sampler(name, factory, self.schedule, config.options)
        return Pipeline(
            _StepNaming(self, sampler),
            sampler,
            NumpyMarchingTets(),
            self.grid,
            deform_scale=self.meta.deform_scale,
            config=dataclasses.replace(config, sampler=name),
            about={"run": str(self.path), "step": self.meta.step},
            families=self.families,
        )


def _grid_factory(registry: Any, grid: ExportedGrid, meta_path: Path) -> tuple[Any, int]:
    """The factory of model.json's grid and the grid's vertex count, counted without building
    it where the factory can (bcc can): a hostile model.json must not build a huge grid
    before the graph's V refutes it.

    :raises ModelFileError: an unknown grid, or a resolution it refuses."""
    try:
        factory = registry.get("grid", grid.name)
        count = getattr(factory, "num_verts", None)
        if count is None:
            return factory, factory(resolution=grid.resolution).num_verts
        return factory, int(count(grid.resolution))
    except MdError as exc:
        raise ModelFileError(f"{meta_path}: grid: {exc}") from None


def _session(path: Path, threads: int | None, provider: str) -> Any:
    if provider in NATIVE:
        from md_exporters.openvino_session import OpenVinoSession

        return OpenVinoSession(session_graph(path, provider), path, threads)
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
    # Idle workers sleep instead of spinning: on a 2-core machine shared with other work
    # (the app, numpy between denoiser calls) spinning took ~10% of a call's time away.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(
            session_graph(path, provider),
            sess_options=options,
            providers=[provider_config(provider, threads)],
        )
    except onnxruntime_errors() as exc:
        on = "" if provider == "cpu" else f" with the {provider} provider"
        raise ModelFileError(
            f"{path}: onnxruntime cannot load it{on} ({' '.join(str(exc).split())[:200]}); "
            "re-export it with md export"
        ) from None


def session_graph(path: Path, provider: str) -> str | bytes:
    """What ``provider``'s session is made from: the file, or for OpenVINO (either way it
    comes) the file's graph with its GroupNorms as reductions and its upsampling as Resize
    (:mod:`md_exporters.openvino_graph`), as bytes. Without the onnx package (an app may
    install the runtime without it) OpenVINO gets the file as it is, which it runs slower."""
    if provider not in ("openvino", "openvino-native"):
        return str(path)
    try:
        import onnx
    except ImportError:
        return str(path)
    model = onnx.load(str(path))
    if group_norms_as_reductions(model) + upsample_copies_as_resize(model) == 0:
        return str(path)
    return model.SerializeToString()


@dataclass(frozen=True, eq=False)
class _StepNaming:
    """The model as its pipeline calls it: a refused output also names the sampler step of
    its timestep (a pipeline's labels are the sampler's, one per step)."""

    model: OnnxModel
    sampler: Sampler

    def __call__(self, x: np.ndarray, t: np.ndarray, label: np.ndarray | None = None) -> np.ndarray:
        try:
            return self.model(x, t, label)
        except ModelOutputError as exc:
            raise exc.at_step(self.sampler.timesteps.tolist()) from None

    def asarray(self, values: np.ndarray) -> np.ndarray:
        return values

    def numpy(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values)


def write_meshes(samples: Iterable[Sample], out: str | Path, fmt: str = "obj") -> list[Path]:
    """Write each sample's mesh, unless empty, as ``out/sample_XXXX.<fmt>`` (its index), as
    ``samples`` yields it."""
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
        help=(
            "a registered sampler: ddim, ddpm, euler-maruyama, dpm-solver-pp "
            "(default: auto, the first choice)"
        ),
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
        "--family",
        default=None,
        metavar="NAME",
        help="generate this family of a model trained on several (model.json's families; "
        "default: none, the unconditional model)",
    )
    parser.add_argument(
        "--guidance",
        type=float,
        metavar="W",
        default=defaults.guidance,
        help="classifier-free guidance of --family: 0 the unconditional model, 1 the family's, "
        "more pushes further toward it, at twice the network work "
        f"(default: {defaults.guidance:g})",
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
        "--provider",
        default="auto",
        choices=("auto", *PROVIDERS, *NATIVE),
        help="onnxruntime execution provider (default: auto, the fastest installed one that "
        "computes what the CPU provider computes; docs/deploy.md)",
    )
    parser.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        default=defaults.refine,
        help="a second pass regenerates the offsets with the rounded SDFs held fixed "
        f"(default: {'on' if defaults.refine else 'off'})",
    )
    parser.add_argument("--raw", action="store_true", help="no small-part removal")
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
            refine=args.refine,
            cleanup=defaults.cleanup if not args.raw else None,
            guidance=args.guidance,
        )
        model = OnnxModel.load(args.model, threads=args.threads, provider=args.provider)
        pipeline = model.pipeline(config)
        pipeline.check_family(args.family)  # before the bar
        with tqdm(total=pipeline.total_steps(args.n), desc="sample", unit="step") as bar:
            # each mesh written as its batch finishes: nothing held grows with --n
            seeds = range(args.seed, args.seed + args.n)
            samples = pipeline.generate(seeds, family=args.family, on_step=bar.update)
            written = write_meshes(samples, args.out, args.format)
    except FieldError as exc:
        flag = "--" + exc.field.replace("_", "-")
        known = flag in parser._option_string_actions
        print(f"Error: {f'{flag} {exc.value}: {exc.problem}' if known else exc}", file=sys.stderr)
        return 1
    except MdError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 1
    empty = args.n - len(written)
    print(
        f"{len(written)} meshes ({empty} empty) in {time.perf_counter() - began:.1f} s "
        f"-> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
