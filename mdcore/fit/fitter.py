"""Fitting: optimise one tet-grid state per shape so its extracted surface matches the mesh.

Two passes, as MeshDiffusion: (1) SDF values and offsets against rendered depth (two layers),
silhouette and chamfer losses with the SDF edge regulariser; (2) SDFs frozen to their signs
(±1), offsets only, same losses. Several shapes are optimised together (a batch) so that a
GPU stays busy; every loss is a per-shape mean, so shapes do not interact.

What a shape is fitted to is a :class:`~mdcore.fit.targets.Target`; where its SDF starts,
:func:`~mdcore.fit.initial_sdf.initial_sdf`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from mdcore.errors import MdError
from mdcore.fit.carving import sign_loss, view_signs
from mdcore.fit.config import FitConfig
from mdcore.fit.initial_sdf import initial_sdf
from mdcore.fit.targets import Target, Views
from mdcore.geometry.hull import close_at_hull, hull_mask
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.packed import host_ints
from mdcore.geometry.surface_points import (
    chamfer,
    nearest,
    sample_oriented_surfaces,
    sample_surface,
)
from mdcore.geometry.tetgrid import TetGrid
from mdcore.render.cameras import Cameras, random_cameras


@dataclass(eq=False)
class FitResult:
    """One shape's fit: its grid state and how near its surface came to the target's."""

    sdf: torch.Tensor  # [V] ±1
    deform: torch.Tensor  # [V, 3] in [-1, 1], 0 where no tet makes surface
    chamfer: float
    chamfer_unfitted: float
    losses: dict[str, float] = field(default_factory=dict)


def sdf_edge_regulariser(grid: TetGrid, sdf: torch.Tensor) -> torch.Tensor:
    """Cross-entropy pulling each end of a sign-changing edge towards the other end's sign.

    nvdiffrec's regulariser: it charges every surface crossing, so spurious ones (floaters,
    internal sheets) that the image losses do not see are removed. A mean over each shape's
    crossing edges, summed over the batch like the other losses: a shape's pull does not
    depend on how many crossings its batch mates have. Masked rather than indexed, so no
    step waits on the device to count the crossings.

    :param sdf: [B, V].
    :returns: scalar.
    """
    edges = grid.tensors(sdf.device).edges
    a, b = sdf[:, edges[:, 0]], sdf[:, edges[:, 1]]  # [B, E]
    crossing = (a > 0) != (b > 0)
    charge = F.binary_cross_entropy_with_logits(
        a, (b > 0).to(a.dtype), reduction="none"
    ) + F.binary_cross_entropy_with_logits(b, (a > 0).to(b.dtype), reduction="none")
    return ((charge * crossing).sum(1) / crossing.sum(1).clamp_min(1)).sum()


def surface_vertices(grid: TetGrid, sdf: torch.Tensor) -> torch.Tensor:
    """[B, V] bool: vertices of tets whose corners do not all share one sign."""
    tets = grid.tensors(sdf.device).tets
    signs = sdf[:, tets] > 0  # [B, T, 4]
    crossing = signs.any(dim=2) & ~signs.all(dim=2)
    used = torch.zeros_like(sdf, dtype=torch.bool)
    index = tets[None].expand(sdf.shape[0], -1, -1)[crossing]  # [N, 4]
    batch = torch.arange(sdf.shape[0], device=sdf.device)[:, None].expand_as(crossing)[crossing]
    used[batch[:, None].expand_as(index), index] = True
    return used


class Fitter:
    """Fits batches of shapes on one grid with one extractor and one renderer.

    :param grid: the tet grid.
    :param extractor: object with ``extract(grid, sdf, positions) -> list[Mesh]``.
    :param renderer: object with ``render(meshes, cameras, size, layers) -> RenderOutput``.
    :param config: the fit settings.
    :param device: where the optimisation runs.
    """

    def __init__(self, grid, extractor, renderer, config: FitConfig, device: torch.device):
        self.grid = grid
        self.extractor = extractor
        self.renderer = renderer
        self.config = config
        self.device = torch.device(device)
        self.verts = grid.tensors(self.device).verts
        self.hull = hull_mask(grid, self.device)

    # rendering -------------------------------------------------------------------------

    def _view_bank(self, targets: Sequence[Target], generator: torch.Generator) -> Views:
        if targets[0].views is not None:
            views = [target.views for target in targets]
            cameras = Cameras(
                torch.stack([v.cameras.view for v in views]),
                torch.stack([v.cameras.fov for v in views]),
                views[0].cameras.near,
                views[0].cameras.far,
            )
            depth = torch.stack([v.depth for v in views])
            return Views(cameras, depth, torch.stack([v.mask for v in views]))
        c = self.config
        cameras = random_cameras(
            len(targets) * c.view_bank,
            radius=c.camera_radius,
            fov_deg=c.camera_fov_deg,
            generator=generator,
            device=self.device,
        ).reshape(len(targets), c.view_bank)
        with torch.no_grad():
            bank = self.renderer.render([t.mesh for t in targets], cameras, c.image_size, layers=2)
        return Views(cameras, bank.depth, bank.mask)

    def _losses(
        self, meshes, pools, bank: Views, pick, generator, normals: bool
    ) -> dict[str, torch.Tensor]:
        """Per-shape losses summed over the batch (so each shape sees its own gradient).

        :param pools: the targets' sample pools and their normals, ``([B, P, 3], [B, P, 3])``;
            None: targets of views alone (no chamfer or normal term).
        :param normals: with the normal term (pass 2, where the mesh topology is fixed).
        """
        c = self.config
        batch = torch.arange(len(meshes), device=self.device)[:, None]
        views = bank.cameras[batch, pick]
        layers, height, width = bank.depth.shape[2:]
        out = self.renderer.render(meshes, views, (height, width), layers=layers)
        mask_t = bank.mask[batch, pick]
        depth_t = bank.depth[batch, pick]
        hit_both = (mask_t > 0.5) & (out.tri_id >= 0)
        scale = self.grid.spacing
        depth_err = (out.depth - depth_t).abs() / scale * hit_both
        depth = (depth_err.flatten(1).sum(1) / hit_both.flatten(1).sum(1).clamp_min(1)).sum()
        mask = (out.mask[:, :, 0] - mask_t[:, :, 0]).square().flatten(1).mean(1).sum()
        if pools is None:
            return {"depth": depth, "mask": mask}
        pool, pool_normals = pools
        has_surface = host_ints([m.num_faces for m in meshes], self.device) > 0
        ours, our_normals = sample_oriented_surfaces(meshes, c.chamfer_points, generator)
        pick_points = torch.randint(
            pool.shape[1],
            (len(meshes), c.chamfer_points),
            device=self.device,
            generator=generator,
        )[..., None].expand(-1, -1, 3)
        theirs = torch.gather(pool, 1, pick_points)
        normal_term = normals and c.normal_weight(self.grid.resolution)
        # the normal term pairs each of our samples with the same nearest one as the chamfer
        at = nearest(ours, theirs) if normal_term else None
        terms = {"depth": depth, "mask": mask}
        terms["chamfer"] = (chamfer(ours, theirs, at) * has_surface).sum() / scale**2
        if normal_term:
            their_normals = torch.gather(pool_normals, 1, pick_points)
            at = at[..., None].expand(-1, -1, 3)
            # unsigned: a fit's faces may wind either way
            agree = (our_normals * torch.gather(their_normals, 1, at)).sum(-1).square()
            terms["normal"] = ((1 - agree).mean(1) * has_surface).sum()
        return terms

    # optimisation ----------------------------------------------------------------------

    def extract(self, sdf: torch.Tensor, deform: torch.Tensor) -> list[Mesh]:
        """The meshes of grid states ``sdf`` [B, V] and ``deform`` [B, V, 3], closed at the
        grid's hull (so the losses see the capped surface a record will give)."""
        positions = self.grid.positions(deform, self.config.deform_scale)
        return self.extractor.extract(self.grid, close_at_hull(self.grid, sdf), positions)

    def _run_pass(
        self,
        sdf: torch.Tensor,
        deform: torch.Tensor,
        targets: Sequence[Target],
        iters: int,
        generator: torch.Generator,
        bank,
        view_sign: torch.Tensor | None,
        on_step: Callable[[], None] | None,
    ) -> dict[str, float]:
        """``iters`` steps on ``sdf`` and ``deform`` (pass 1), or on ``deform`` alone with
        ``view_sign`` None (pass 2: the SDFs frozen)."""
        c = self.config
        optimise_sdf = view_sign is not None
        groups = []
        if not optimise_sdf or c.offsets_in_pass1:
            groups.append({"params": [deform], "lr": c.lr_deform})
        if optimise_sdf:
            groups.append({"params": [sdf], "lr": c.lr_sdf})
        # fused on CUDA: one update kernel per group, its step count kept on the device
        optimiser = torch.optim.Adam(groups, fused=self.device.type == "cuda")
        weights = {
            "depth": c.w_depth,
            "mask": c.w_mask,
            "chamfer": c.w_chamfer,
            "normal": c.normal_weight(self.grid.resolution),
        }
        banked = bank.depth.shape[1]
        pools = None
        if targets[0].points is not None:  # stacked once, not every step
            pools = (
                torch.stack([t.points for t in targets]),
                torch.stack([t.normals for t in targets]),
            )
        terms: dict[str, torch.Tensor] = {}
        for step in range(iters):
            pick = torch.randint(
                banked, (len(targets), c.views), device=self.device, generator=generator
            )
            meshes = self.extract(sdf, deform)
            if all(m.num_faces == 0 for m in meshes):
                break
            terms = self._losses(meshes, pools, bank, pick, generator, not optimise_sdf)
            loss = sum(weights[name] * term for name, term in terms.items())
            if optimise_sdf:
                w0, w1 = c.sdf_reg
                weight = w0 + (w1 - w0) * min(1.0, step / max(1, c.sdf_reg_steps - 1))
                # on the field the extraction sees: a regulariser on the raw values at the
                # hull drifted them (four times the steps gave 12x the chamfer at R=16)
                closed = close_at_hull(self.grid, sdf)
                terms["sdf_reg"] = sdf_edge_regulariser(self.grid, closed)
                terms["sign"] = sign_loss(closed, view_sign)
                loss = loss + weight * terms["sdf_reg"] + c.w_sign * terms["sign"]
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            with torch.no_grad():
                deform.clamp_(-1.0, 1.0)  # clipped, not tanh-ed: offsets use the whole range
            if on_step is not None:
                on_step()
        # read back once: a host sync per step would stall a GPU between steps
        return {k: float(v.detach()) / len(targets) for k, v in terms.items()}

    def fit(
        self, targets: Sequence[Target], on_step: Callable[[], None] | None = None
    ) -> list[FitResult]:
        """Fit each target; ``on_step`` is called after every optimisation step."""
        c = self.config
        if len({target.views is None for target in targets}) > 1:
            raise MdError("a batch mixes mesh targets and view targets; fit them apart")
        generator = torch.Generator(device=self.device).manual_seed(c.seed)
        sdf = initial_sdf(self.grid, targets, c).requires_grad_(True)
        deform = torch.zeros(len(targets), self.grid.num_verts, 3, device=self.device)
        deform.requires_grad_(c.offsets_in_pass1)
        bank = self._view_bank(targets, generator)
        with torch.no_grad():
            # the hull is held outside whatever the views say, so its signs are undecided
            view_sign = torch.where(self.hull, 0.0, view_signs(self.verts, bank, self.grid.spacing))
        losses = self._run_pass(
            sdf, deform, targets, c.iters_sdf, generator, bank, view_sign, on_step
        )
        deform.requires_grad_(True)
        with torch.no_grad():
            signs = close_at_hull(self.grid, torch.where(sdf > 0, 1.0, -1.0))
        losses = self._run_pass(
            signs, deform, targets, c.iters_offsets, generator, bank, None, on_step
        )
        with torch.no_grad():
            deform = torch.where(surface_vertices(self.grid, signs)[..., None], deform, 0.0)
            return self._results(signs, deform, targets, losses)

    def _results(self, signs, deform, targets: Sequence[Target], losses) -> list[FitResult]:
        """Each shape's result with its chamfer to the source, fitted and with offsets at
        zero: all 2B grids are extracted in one call and the chamfers read back at once."""
        both = self.chamfers(
            torch.cat([signs, signs]),
            torch.cat([deform, torch.zeros_like(deform)]),
            [*targets, *targets],
        )
        fitted, unfitted = both[: len(targets)], both[len(targets) :]
        signs, deform = signs.cpu(), deform.cpu()
        return [
            FitResult(signs[b], deform[b], fitted[b], unfitted[b], losses)
            for b in range(len(targets))
        ]

    def chamfers(
        self, sdf: torch.Tensor, deform: torch.Tensor, targets: Sequence[Target]
    ) -> list[float]:
        """Chamfer (squared distances, normalised units) between each extracted grid state
        (``sdf`` [B, V], ``deform`` [B, V, 3]) and its target's boundary samples; inf for a
        grid with no surface, nan for a target of views alone (its grid is not extracted)."""
        values = sdf.new_full((len(targets),), math.nan)
        measured = [b for b, target in enumerate(targets) if target.points is not None]
        if not measured:
            return values.tolist()
        rows = host_ints(measured, sdf.device)
        n = self.config.eval_points
        found = []
        for mesh, b in zip(self.extract(sdf[rows], deform[rows]), measured, strict=True):
            if mesh.num_faces == 0:
                found.append(sdf.new_tensor(math.inf))
            else:
                # a generator per shape: its chamfer does not depend on its batch
                generator = torch.Generator(device=self.device).manual_seed(self.config.seed + 1)
                ours = sample_surface(mesh.verts, mesh.faces, n, generator)
                found.append(chamfer(ours, targets[b].points[:n]))
        values[rows] = torch.stack(found)
        return values.tolist()
