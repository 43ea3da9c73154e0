"""Fitting on small grids: the passes, the records, resume, failures, sharding."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from torch.utils._python_dispatch import TorchDispatchMode

from mdcore import get
from mdcore.errors import FieldError
from mdcore.fit.config import fit_config
from mdcore.fit.dataset import Shard, find_sources, fit_dataset
from mdcore.fit.fitter import Fitter, sdf_edge_regulariser, surface_vertices
from mdcore.fit.targets import Target, make_target
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.mesh_io import save_mesh
from mdcore.geometry.procedural import make_instance
from mdcore.geometry.surface_points import boundary_samples, sample_surface
from mdcore.records.record import GridRecord, load_record, record_to_mesh, save_record

CONFIG = fit_config("fast", iters_sdf=12, iters_offsets=24, image_size=64, eval_points=4000)
EXTRACTOR = get("extractor", "marching-tets")()


def fitter(resolution=16, config=CONFIG) -> Fitter:
    return Fitter(
        get("grid", "bcc")(resolution=resolution),
        get("extractor", "marching-tets")(),
        get("renderer", "torch")(device="cpu"),
        config,
        torch.device("cpu"),
    )


def blob() -> Mesh:
    """A box and a sphere, overlapping: not grid-aligned, so offsets have work to do."""
    box = trimesh.creation.box([0.5, 0.3, 0.4])
    ball = trimesh.creation.icosphere(2, radius=0.22)
    ball.apply_translation([0.2, 0.1, 0.05])
    return Mesh.from_trimesh(trimesh.util.concatenate([box, ball]))


@pytest.fixture(scope="module")
def fitted():
    f = fitter()
    target = make_target(blob(), CONFIG, torch.device("cpu"))
    return f, target, f.fit([target])[0]


def test_fit_beats_the_unfitted_grid(fitted):
    _, _, result = fitted
    assert result.chamfer < 0.5 * result.chamfer_unfitted


def test_second_pass_holds_sdf_at_plus_minus_one(fitted):
    f, _, result = fitted
    assert set(result.sdf.unique().tolist()) == {-1.0, 1.0}
    assert result.deform.abs().max() <= 1.0
    # offsets survive only on vertices of tets that make surface
    idle = ~surface_vertices(f.grid, result.sdf[None])[0]
    assert idle.any() and result.deform[idle].abs().max() == 0
    assert result.deform[~idle].abs().max() > 0.1


def test_reported_chamfer_is_the_extracted_surface_against_the_source(fitted):
    f, target, result = fitted
    (mesh,) = f.extract(result.sdf[None], result.deform[None])
    points = sample_surface(mesh.verts, mesh.faces, 4000, torch.Generator().manual_seed(5))
    # squared nearest-neighbour distances both ways, by brute force (not the fit's chamfer)
    squared = torch.cdist(points.double(), target.points[:4000].double()) ** 2
    expected = float(squared.min(1).values.mean() + squared.min(0).values.mean())
    assert expected == pytest.approx(result.chamfer, rel=0.25)


def test_a_batch_reports_each_shape_the_chamfer_it_gets_alone(fitted):
    f, target, result = fitted
    sdf, deform = result.sdf[None], result.deform[None]
    (alone,) = f.chamfers(sdf, deform, [target])
    empty = torch.ones_like(sdf)  # all outside: no surface
    views_only = Target(mesh=None, points=None)
    batched = f.chamfers(
        torch.cat([sdf, empty, sdf, sdf]),
        torch.cat([deform] * 4),
        [target, target, views_only, target],
    )
    assert batched[1] == math.inf and math.isnan(batched[2])
    assert batched[0] == batched[3] == alone == pytest.approx(result.chamfer)


# end to end: fit -> record -> mesh, against references that share no code with the fit -----

RADIUS = 0.3


def sphere() -> Mesh:
    return Mesh.from_trimesh(trimesh.creation.icosphere(4, radius=RADIUS))


def sphere_chamfer(mesh: Mesh, n: int = 30000) -> float:
    """Chamfer (squared distances) between a mesh and the exact sphere, sampled by trimesh:
    mesh samples against the analytic distance, sphere samples against dense mesh samples."""
    from scipy.spatial import cKDTree

    tm = mesh.to_trimesh()
    ours = trimesh.sample.sample_surface(tm, n, seed=1)[0]
    rng = np.random.default_rng(2)
    theirs = rng.standard_normal((n // 3, 3))
    theirs *= RADIUS / np.linalg.norm(theirs, axis=1, keepdims=True)
    to_sphere = (np.linalg.norm(ours, axis=1) - RADIUS) ** 2
    to_mesh = cKDTree(ours).query(theirs)[0] ** 2
    return float(to_sphere.mean() + to_mesh.mean())


def record_of(f: Fitter, result) -> GridRecord:
    return GridRecord(
        result.sdf, result.deform, f.grid.name, f.grid.resolution, f.config.deform_scale
    )


@pytest.fixture(scope="module")
def fitted_sphere(tmp_path_factory):
    """The sphere fitted at R=16, saved as a record and extracted from the loaded record."""
    f = fitter()
    result = f.fit([make_target(sphere(), CONFIG, torch.device("cpu"))])[0]
    path = tmp_path_factory.mktemp("sphere") / "sphere.safetensors"
    save_record(path, record_of(f, result))
    return f, result, record_to_mesh(load_record(path), EXTRACTOR)


def test_a_fitted_sphere_is_within_a_fixed_distance_of_the_sphere(fitted_sphere):
    f, result, mesh = fitted_sphere
    step = f.grid.spacing
    # fixed bounds, measured: chamfer 0.007 steps^2 (0.21 with pass 2 skipped), every vertex
    # within 0.41 steps of the sphere (1.05), volume 0.7% short (10% over)
    assert sphere_chamfer(mesh) < 0.02 * step**2
    tm = mesh.to_trimesh()
    assert np.abs(np.linalg.norm(tm.vertices, axis=1) - RADIUS).max() < 0.6 * step
    assert tm.is_watertight
    assert tm.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.02)


def test_the_record_holds_the_fit_result_and_extracts_its_surface(fitted_sphere):
    f, result, mesh = fitted_sphere
    (direct,) = f.extract(result.sdf[None], result.deform[None])
    assert result.deform.abs().max() > 0.3  # offsets did move vertices
    torch.testing.assert_close(
        mesh.verts, direct.verts.detach(), rtol=0, atol=1e-3 * f.grid.spacing
    )
    assert torch.equal(mesh.faces, direct.faces)


def test_the_second_pass_moves_the_surface_onto_the_shape(fitted_sphere):
    from dataclasses import replace

    f, result, mesh = fitted_sphere
    without = replace(CONFIG, iters_offsets=0)
    signs_only = fitter(config=without)
    first = signs_only.fit([make_target(sphere(), without, torch.device("cpu"))])[0]
    assert first.deform.abs().max() == 0  # pass 1 leaves the offsets alone
    (unmoved,) = signs_only.extract(first.sdf[None], first.deform[None])
    # measured 0.007 steps^2 with pass 2 and 0.21 without: pass 2 is what fits the shape
    assert sphere_chamfer(mesh) < 0.1 * sphere_chamfer(unmoved)
    assert result.chamfer < 0.5 * first.chamfer


class RecordingFitter(Fitter):
    """A fitter that keeps what it returned, to compare the dataset's files with."""

    def fit(self, targets, on_step=None):
        self.results = super().fit(targets, on_step)
        return self.results


def test_fit_dataset_writes_the_fit_result_and_a_mesh_close_to_the_source(tmp_path):
    from scipy.spatial import cKDTree

    shapes, out = tmp_path / "shapes", tmp_path / "grids"
    source = trimesh.Trimesh(blob().verts.numpy(), blob().faces.numpy())
    save_mesh(source, shapes / "blob.obj")
    f = RecordingFitter(
        get("grid", "bcc")(resolution=16),
        get("extractor", "marching-tets")(),
        get("renderer", "torch")(device="cpu"),
        CONFIG,
        torch.device("cpu"),
    )
    assert fit_dataset(find_sources([shapes]), out, f).done == 1
    (result,) = f.results
    record = load_record(out / "blob.safetensors")
    assert torch.equal(record.sdf, result.sdf)
    assert torch.equal(record.deform, result.deform.half().float())  # stored as float16
    assert record.deform.abs().max() > 0.3 and record.deform_scale == CONFIG.deform_scale
    (line,) = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert line["chamfer"] == result.chamfer == record.metadata["chamfer"]

    # the record's mesh against the source as load_mesh normalises it: box centre at 0,
    # longest side 0.9, worked out here by hand
    lo, hi = source.bounds
    normalised = trimesh.Trimesh(
        (source.vertices - (lo + hi) / 2) * 0.9 / (hi - lo).max(), source.faces
    )
    mesh = record_to_mesh(record, EXTRACTOR).to_trimesh()
    ours = trimesh.sample.sample_surface(mesh, 30000, seed=3)[0]
    # on the boundary of the blob's solid: the ball's faces inside the box are no surface of it
    theirs = boundary_samples(
        torch.as_tensor(normalised.vertices),
        torch.as_tensor(normalised.faces),
        30000,
        torch.Generator().manual_seed(4),
    )[0].numpy()
    cd = (cKDTree(theirs).query(ours)[0] ** 2).mean() + (cKDTree(ours).query(theirs)[0] ** 2).mean()
    # measured 0.028 steps^2 fitted and 0.27 unfitted (pass 2 skipped, or offsets lost)
    assert cd < 0.1 * f.grid.spacing**2, cd / f.grid.spacing**2


def test_sdf_regulariser_is_zero_without_crossings_and_charges_crossings():
    grid = get("grid", "bcc")(resolution=8)
    assert sdf_edge_regulariser(grid, torch.ones(1, grid.num_verts)).item() == 0.0
    sdf = grid.tensors().verts[:, 0][None].clone().requires_grad_(True)  # a plane x = 0
    loss = sdf_edge_regulariser(grid, sdf)
    loss.backward()
    # descent moves each end of a crossing edge towards the other's sign
    g, s = sdf.grad[0], sdf.detach()[0]
    assert torch.all(g[s > 0] >= 0) and torch.all(g[s < 0] <= 0)
    assert g[s > 0].max() > 0 and g[s < 0].min() < 0
    far = s.abs() > 3 * grid.spacing
    assert torch.all(g[far] == 0)


def test_a_shape_gets_the_same_regulariser_pull_in_any_batch():
    """Batch mates with many crossings (or none) must not dilute a shape's pull."""
    grid = get("grid", "bcc")(resolution=8)
    verts = grid.tensors().verts
    plane = verts[:, 0] - 0.1
    ripples = torch.sin(12 * verts).sum(1)  # many more crossings than the plane
    alone = plane[None].clone().requires_grad_(True)
    sdf_edge_regulariser(grid, alone).backward()
    batch = torch.stack([plane, ripples, torch.ones_like(plane)]).requires_grad_(True)
    loss = sdf_edge_regulariser(grid, batch)
    loss.backward()
    assert torch.allclose(batch.grad[0], alone.grad[0], rtol=1e-6, atol=0)
    assert torch.all(batch.grad[2] == 0)
    each = [float(sdf_edge_regulariser(grid, row[None])) for row in batch.detach()]
    assert loss.item() == pytest.approx(sum(each), rel=1e-6)


def test_sdf_regulariser_and_surface_vertices_against_loops_over_edges_and_tets():
    """Against the definitions, written out edge by edge and tet by tet in numpy."""
    grid = get("grid", "bcc")(resolution=8)
    rng = np.random.default_rng(4)
    sdf = np.linalg.norm(grid.verts, axis=1) - 0.3 + rng.normal(0, 0.05, (2, grid.num_verts))
    sdf[1] = -sdf[0]  # the same surface seen from the other side
    edge_terms = []
    for row in sdf:
        terms = []
        for a, b in grid.edges:
            if (row[a] > 0) != (row[b] > 0):
                for x, other in ((row[a], row[b]), (row[b], row[a])):
                    target = float(other > 0)  # pull each end towards the other's sign
                    terms.append(np.log1p(np.exp(-abs(x))) + max(x, 0) - x * target)
        edge_terms.append(terms)
    # the two ends' cross-entropies averaged over each shape's crossing edges, summed
    expected = sum(2 * np.mean(terms) for terms in edge_terms)
    got = sdf_edge_regulariser(grid, torch.from_numpy(sdf))
    assert float(got) == pytest.approx(expected, rel=1e-12)

    used = np.zeros_like(sdf, dtype=bool)
    for b, row in enumerate(sdf):
        for tet in grid.tets:
            outside = row[tet] > 0
            if outside.any() and not outside.all():
                used[b, tet] = True
    assert 0 < used.sum() < used.size
    assert np.array_equal(surface_vertices(grid, torch.from_numpy(sdf)).numpy(), used)


def write_meshes(folder, count):
    for i in range(count):
        mesh = trimesh.creation.box([0.3 + 0.05 * i, 0.4, 0.35])
        save_mesh(mesh, folder / f"box{i}.obj")


def test_dataset_resume_failures_and_records(tmp_path):
    shapes, out = tmp_path / "shapes", tmp_path / "grids"
    write_meshes(shapes, 2)
    (shapes / "broken.obj").write_text("this is not a mesh\n")
    f = fitter(8, fit_config("fast", iters_sdf=3, iters_offsets=3, image_size=32))
    summary = fit_dataset(find_sources([shapes]), out, f, batch=2)
    assert summary.done == 2 and [s for s, _ in summary.failed] == [str(shapes / "broken.obj")]
    lines = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert {line["status"] for line in lines} == {"ok", "failed"}
    ok = [line for line in lines if line["status"] == "ok"]
    assert all(line["chamfer"] < line["chamfer_unfitted"] for line in ok)
    record = load_record(out / ok[0]["record"])
    assert (
        record.metadata["source"] == ok[0]["source"] and len(record.metadata["source_sha256"]) == 64
    )
    assert record_to_mesh(record, EXTRACTOR).num_faces > 0

    again = fit_dataset(find_sources([shapes]), out, f, batch=2)
    assert (again.done, again.skipped, len(again.failed)) == (0, 2, 1)


def test_sharding_covers_every_shape_exactly_once():
    items = list(range(23))
    shards = [Shard.parse(f"{i}/4").select(items) for i in range(4)]
    assert sorted(sum(shards, [])) == items
    with pytest.raises(FieldError, match="shard='4/4': expected i/n with 0 <= i < n") as caught:
        Shard.parse("4/4")
    assert caught.value.field == "shard"


def test_sources_named_after_their_relative_paths(tmp_path):
    nested = tmp_path / "03001627" / "abc" / "models"
    nested.mkdir(parents=True)
    save_mesh(trimesh.creation.box([0.2] * 3), nested / "model_normalized.obj")
    (source,) = find_sources([tmp_path])
    assert source.record == "03001627--abc--models--model_normalized.safetensors"


def test_fitting_four_times_longer_is_not_worse():
    # Before the fix (offsets in pass 1, the regulariser's decay tied to the pass length)
    # four times the steps gave a ten times worse chamfer on these chairs (docs/fitting.md).
    # The sign term (w_sign) came later and hides most of that drift, so it is off here: with
    # it off, the settings before the fix give 2.9x (measured at these sizes), the defaults
    # 0.94x; with it on, 1.02x and 1.05x, and no test would see the fix undone.
    from mdcore.geometry.procedural import make_instance

    chairs = [
        Mesh.from_trimesh(make_instance("chair", get("shape", "chair"), 0, i)[0]) for i in (0, 1)
    ]
    chamfers = {}
    for iters in (160, 640):
        config = fit_config("default", iters=iters, eval_points=8000, image_size=64, w_sign=0.0)
        fit = fitter(16, config)
        results = fit.fit([make_target(m, config, torch.device("cpu")) for m in chairs])
        chamfers[iters] = sum(r.chamfer for r in results) / len(results)
    assert chamfers[640] <= 1.1 * chamfers[160], chamfers


def test_random_init_reaches_the_winding_init_chamfer():
    # From random signs the image and chamfer terms alone left about half the far vertices
    # inside: chamfer 2e-2 against 3e-4 at R=16 (docs/fitting.md). The views' signs
    # (mdcore.fit.carving) reach them.
    from mdcore.geometry.procedural import make_instance

    chairs = [
        Mesh.from_trimesh(make_instance("chair", get("shape", "chair"), 0, i)[0]) for i in (0, 1)
    ]
    chamfers = {}
    for init in ("winding", "random"):
        config = fit_config("default", init=init, eval_points=8000)
        fit = fitter(16, config)
        results = fit.fit([make_target(m, config, torch.device("cpu")) for m in chairs])
        chamfers[init] = sum(r.chamfer for r in results) / len(results)
    assert chamfers["random"] <= 2 * chamfers["winding"], chamfers


def test_the_normal_term_raises_normal_consistency():
    # pass 2's normal term against the source's normals flattens the bumps that the depth
    # and chamfer terms leave: at R=24 NC 0.814 -> 0.869 for 8% more chamfer (docs/fitting.md)
    from mdcore.eval.surface_quality import surface_quality
    from mdcore.geometry.procedural import make_instance

    chair = Mesh.from_trimesh(make_instance("chair", get("shape", "chair"), 0, 0)[0])
    scores = {}
    for weight in (0.0, 5.0):
        config = fit_config("default", w_normal=weight, eval_points=8000)
        fit = fitter(24, config)
        target = make_target(chair, config, torch.device("cpu"))
        (result,) = fit.fit([target])
        (mesh,) = fit.extract(result.sdf[None], result.deform[None])
        scores[weight] = (surface_quality(mesh, chair, points=8000), result.chamfer)
    (without, chamfer_without), (with_term, chamfer_with) = scores[0.0], scores[5.0]
    assert with_term.normal_consistency > without.normal_consistency + 0.03, scores
    assert chamfer_with < 1.25 * chamfer_without, scores


def test_the_normal_weight_holds_at_r64_and_falls_with_r_squared_below():
    config = fit_config("default", w_normal=4.0)
    assert [config.normal_weight(r) for r in (16, 32, 64, 128)] == [0.25, 1.0, 4.0, 4.0]


class _CountOps(TorchDispatchMode):
    """Counts the aten calls that compute (views and aliases launch nothing on a GPU)."""

    VIEWS = frozenset(
        [
            "view",
            "select",
            "slice",
            "expand",
            "unsqueeze",
            "reshape",
            "detach",
            "t",
            "as_strided",
            "_unsafe_view",
            "permute",
            "transpose",
            "squeeze",
            "alias",
            "unbind",
            "split",
            "split_with_sizes",
            "narrow",
            "lift_fresh",
            "empty",
            "empty_like",
            "diagonal",
        ]
    )

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += func.__name__.split(".")[0] not in self.VIEWS
        return func(*args, **(kwargs or {}))


def test_a_fit_step_costs_about_as_many_ops_for_eight_shapes_as_for_two():
    """On a GPU each op is a launch and the fit is launch-bound: a loop over the meshes
    inside the step (61 ops a shape per step before the packed sampling and projection)
    would make batching pay little."""
    chairs = [
        Mesh.from_trimesh(make_instance("chair", get("shape", "chair"), 0, i)[0]) for i in range(8)
    ]

    def ops_per_step(count: int) -> float:
        totals = []
        for offsets in (2, 4):
            config = fit_config("fast", iters_sdf=2, iters_offsets=offsets, image_size=32)
            targets = [make_target(m, config, torch.device("cpu")) for m in chairs[:count]]
            counter = _CountOps()
            with counter:
                fitter(12, config).fit(targets)
            totals.append(counter.count)
        return (totals[1] - totals[0]) / 2

    two, eight = ops_per_step(2), ops_per_step(8)
    assert two > 300  # the step was counted
    # what still grows on the CPU: a KD-tree per shape in the nearest-neighbour search (4 ops
    # a shape) and the silhouette walk's early exit, which more shapes delay (6-7)
    assert (eight - two) / 6 <= 16


@pytest.mark.parametrize("family", ["chair", "table"])
def test_a_fit_of_a_closed_shape_reaching_the_grid_hull_is_watertight(family):
    """A procedural shape normalised into [-0.45, 0.45]^3 reaches within 0.0065 of the R=24
    grid's hull: the fit's record extracts closed (before the closure at the hull, 3 of 4
    R=24 chairs came out with 8 to 44 open edges)."""
    mesh = Mesh.from_trimesh(make_instance(family, get("shape", family), 0, 0)[0])
    f = fitter(24, fit_config("fast", iters_sdf=8, iters_offsets=8, image_size=48))
    result = f.fit([make_target(mesh, f.config, torch.device("cpu"))])[0]
    (surface,) = f.extract(result.sdf[None], result.deform[None])
    shape = trimesh.Trimesh(surface.verts.detach().numpy(), surface.faces.numpy(), process=False)
    edges, counts = np.unique(np.sort(shape.edges, axis=1), axis=0, return_counts=True)
    assert (counts == 2).all() and shape.is_winding_consistent
    assert np.abs(shape.vertices).max() > 0.44  # it does reach the hull's neighbourhood
    assert (result.sdf[torch.from_numpy(f.grid.hull_vertices())] == 1).all()
