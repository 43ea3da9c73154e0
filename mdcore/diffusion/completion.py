"""Single-view shape completion, as MeshDiffusion: a one-view fit fixes the grid entries the
view determines, and the generation pipeline fills in the rest by replacement.

A grid vertex is known when the view sees it: inside the image and in front of the seen
surface, or on it within one grid cell (:data:`TOLERANCE_STEPS` lattice steps): free space
and the visible surface. It is unknown farther behind the seen surface (occluded) and
outside the image or the camera's depth range. Known vertices take the one-view fit's
state: SDF ±1 (as the training records) and its offsets.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mdcore.atomic import atomic_write_npy, atomic_write_text
from mdcore.diffusion.guidance import family_fields
from mdcore.diffusion.loop import check_free_last
from mdcore.diffusion.pipeline import Condition, Pipeline
from mdcore.eval.surface_quality import surface_quality
from mdcore.fit.config import FitConfig
from mdcore.fit.depth_view import DepthView, behind_surface
from mdcore.fit.fitter import FitResult
from mdcore.fit.one_view import fit_view
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid
from mdcore.protocols import Extractor, Renderer
from mdcore.records.sample_set import SampleSet

#: how far behind the seen surface a vertex still counts as on it, in lattice steps: one
#: cubic cell of the BCC lattice, as thick as the one-view fit's starting shell. One step
#: left visible parts as thin as the shell to the model, which opened holes in them (five
#: held-out chairs at R=16: chamfer to the whole chair 4.2e-3 with two steps, 5.6e-3 with one)
TOLERANCE_STEPS = 2.0


def known_vertices(grid: TetGrid, view: DepthView) -> torch.Tensor:
    """[V] bool: the grid vertices (at rest) that ``view`` determines (see the module)."""
    behind = behind_surface(view, grid.tensors("cpu").verts)
    return behind <= TOLERANCE_STEPS * grid.spacing


def view_condition(
    grid: TetGrid, view: DepthView, fit: FitResult, *, free_last: int = 0
) -> Condition:
    """What every completion holds: the one-view fit's state [V, 4] at the vertices the view
    determines; ``free_last`` frees them for the first pass's last steps."""
    known = torch.cat([fit.sdf[:, None], fit.deform], dim=1).float()
    mask = known_vertices(grid, view)[:, None]
    return Condition(known.numpy(), mask.numpy(), free_last)


@dataclasses.dataclass(frozen=True, eq=False)
class ViewFit:
    """The one-view fit a completion holds.

    :ivar condition: the known entries, from the fit.
    :ivar mesh: the fit's own surface (numpy arrays), cleaned as the pipeline's config says.
    """

    condition: Condition
    mesh: Mesh


def fit_to_view(
    pipeline: Pipeline,
    view: DepthView,
    config: FitConfig,
    *,
    extractor: Extractor,
    renderer: Renderer,
    device: torch.device | str = "cpu",
    free_last: int = 0,
    on_step: Callable[[], Any] | None = None,
) -> ViewFit:
    """Fit ``pipeline``'s grid to the one ``view`` (``config``'s two passes, with its
    ``extractor`` and ``renderer`` on ``device``) and hold what it determines.

    :raises FieldError: ``free_last`` is not below the pipeline's steps (before the fit).
    """
    check_free_last(free_last, pipeline.config.steps)
    config = dataclasses.replace(config, deform_scale=pipeline.deform_scale)
    device = torch.device(device)
    fit = fit_view(
        view, pipeline.grid, config, device, extractor=extractor, renderer=renderer, on_step=on_step
    )
    condition = view_condition(pipeline.grid, view, fit, free_last=free_last)
    (mesh,) = pipeline.meshes(condition.known[None])
    return ViewFit(condition, mesh)


def take_view(
    out: Path,
    renderer: Renderer,
    device: torch.device | str = "cpu",
    *,
    mesh: Path | None = None,
    view: int = 0,
    size: int = 128,
    depth: Path | None = None,
    camera: Path | None = None,
) -> tuple[Mesh | None, DepthView, dict[str, Any]]:
    """The view a completion holds: view ``view`` of ``size`` px of the ``mesh`` file
    (normalised as md fit normalises; written as ``out/camera.json`` and ``out/depth.npy``,
    which ``depth`` and ``camera`` take back), or the ``depth`` image of the ``camera`` file.

    :returns: the source mesh (None for a depth image), the view, and what was given (for
        the records)."""
    from mdcore.fit.depth_view import load_depth, render_view
    from mdcore.fit.view_camera import ViewCamera
    from mdcore.geometry.mesh_io import load_mesh

    if mesh is None:
        given = {"depth": str(depth), "camera": str(camera)}
        return None, load_depth(depth, ViewCamera.load(camera)), given
    source = load_mesh(mesh)
    taken = render_view(source.to(device), ViewCamera.orbit(view, size=size), renderer)
    atomic_write_text(out / "camera.json", taken.camera.to_json())
    atomic_write_npy(out / "depth.npy", taken.saved_depth())
    return source, taken, {"mesh": str(mesh), "view": view}


def scores(mesh: Mesh, source: Mesh | None, points: int) -> dict[str, float | None]:
    """Chamfer, normal consistency and F-score of ``mesh`` against the ``source`` mesh
    (nothing without one); an empty mesh scores chamfer null."""
    if source is None:
        return {}
    quality = surface_quality(mesh.as_torch(), source, points=points)
    return {
        "chamfer": quality.chamfer if math.isfinite(quality.chamfer) else None,
        "normal_consistency": quality.normal_consistency,
        "f_score": quality.f_score,
    }


@dataclasses.dataclass(frozen=True, eq=False)
class Completed:
    """What :func:`complete` wrote.

    :ivar fit: the one-view fit's log line; ``completions`` the completions', in order.
    :ivar meshes: the fit's mesh, then each completion's.
    """

    fit: dict[str, Any]
    completions: list[dict[str, Any]]
    meshes: list[Mesh]


def complete(
    pipeline: Pipeline,
    fitted: ViewFit,
    seeds: Sequence[int],
    out: SampleSet,
    *,
    about: Mapping[str, Any],
    fit_about: Mapping[str, Any] | None = None,
    source: Mesh | None = None,
    eval_points: int = 30_000,
    family: str | None = None,
    on_step: Callable[[], Any] | None = None,
) -> Completed:
    """Write the one-view fit (``one_view``), the completions of ``seeds``
    (``complete_XXXX``) and ``known.npy`` (the held vertices, [V] bool) into ``out``.

    :param about: what every record says it came from (run, step, the view given);
        ``fit_about`` adds the fit's own (its preset).
    :param source: the whole mesh the view was taken of, if known: every result's log line
        then holds its :func:`scores` against it, from ``eval_points`` samples a surface.
    :param family: the family the completions are generated as (a model of families).
    """
    condition = fitted.condition
    fit = out.write(
        "one_view",
        condition.known,
        fitted.mesh,
        record={**about, **(fit_about or {})},
        line={
            "name": "one_view",
            "known_vertices": int(condition.mask[:, 0].sum()),
            "vertices": pipeline.grid.num_verts,
            **scores(fitted.mesh, source, eval_points),
        },
    )
    config = pipeline.config
    lines, meshes = [], [fitted.mesh]
    for s in pipeline.generate(seeds, condition=condition, family=family, on_step=on_step):
        name = f"complete_{s.index:04d}"
        settings = {
            "seed": s.seed,
            "sampler": config.sampler,
            "steps": config.steps,
            "free_last": condition.free_last,
        }
        settings |= family_fields(family, config.guidance)
        line = {"name": name, "index": s.index, "refine": config.refine}
        line |= {"seconds": round(s.seconds, 4), **settings, **scores(s.mesh, source, eval_points)}
        lines.append(out.write(name, s.x, s.mesh, record={**about, **settings}, line=line))
        meshes.append(s.mesh)
    atomic_write_npy(out.out / "known.npy", condition.mask[:, 0])
    return Completed(fit, lines, meshes)
