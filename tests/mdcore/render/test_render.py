"""The shared differentiable half of rendering: analytic scenes, gradients, antialiasing."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from md_plugins.renderers.torch_rasterizer import TorchRasterizer
from mdcore import pick
from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.packed import pack_meshes
from mdcore.render import antialias
from mdcore.render.antialias import SILHOUETTE_STEPS, face_adjacency, silhouette_mask
from mdcore.render.backend import broadcast_cameras
from mdcore.render.cameras import look_at
from mdcore.render.interpolate import interpolate
from mdcore.render.screen import project_packed
from mdcore.render.shade import shade
from mdcore.render.types import BACKGROUND_DEPTH

FOV = 40.0
SIZE = 64


def cube(dtype=torch.float32) -> Mesh:
    return Mesh.from_trimesh(trimesh.creation.box((1.0, 1.0, 1.0)), dtype=dtype)


def square(half: float, dtype=torch.float64) -> Mesh:
    verts = torch.tensor(
        [[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]],
        dtype=dtype,
    )
    return Mesh(verts, torch.tensor([[0, 1, 2], [0, 2, 3]]))


def front_camera(distance: float = 3.0):
    return look_at(torch.tensor([[0.0, 0.0, distance]]), fov_deg=FOV)


def focal() -> float:
    return 0.5 * SIZE / math.tan(math.radians(0.5 * FOV))


def test_cube_front_face_area_and_depth():
    out = TorchRasterizer().render(cube(), front_camera(), SIZE, layers=2)
    assert out.mask.shape == (1, 1, 2, SIZE, SIZE) and out.normal.shape[-1] == 3
    side = focal() * 1.0 / 2.5  # front face at depth 2.5
    covered = out.tri_id[0, 0, 0] >= 0
    centres = torch.arange(SIZE) + 0.5 - SIZE / 2
    per_row = int((centres.abs() < side / 2).sum())  # pixel centres inside the square, a side
    assert int(covered.sum()) == per_row**2
    assert abs(int(covered.sum()) - side**2) <= 2 * side + 1  # hard count: within a row
    assert abs(float(out.mask[0, 0, 0].sum()) - side**2) < 0.1 * side  # antialiased area
    depth = out.depth[0, 0, 0]
    assert torch.allclose(depth[covered], torch.tensor(2.5), atol=1e-5)
    assert torch.all(depth[~covered] == BACKGROUND_DEPTH)
    normals = out.normal[0, 0, 0][covered]
    assert torch.allclose(normals, torch.tensor([0.0, 0.0, 1.0]).expand_as(normals), atol=1e-6)
    assert torch.allclose(out.bary[0, 0, 0][covered].sum(-1), torch.tensor(1.0), atol=1e-5)


def test_cube_second_layer_sees_back_face():
    out = TorchRasterizer().render(cube(), front_camera(), SIZE, layers=2)
    back_half = focal() * 0.5 / 3.5  # the back face's square, at depth 3.5
    centre = torch.arange(SIZE) + 0.5 - SIZE / 2
    inner = (centre.abs() < back_half - 1.0)[:, None] & (centre.abs() < back_half - 1.0)[None]
    assert inner.sum() > 200
    depth = out.depth[0, 0, 1]
    assert torch.allclose(depth[inner], torch.tensor(3.5), atol=1e-5)
    normals = out.normal[0, 0, 1][inner]
    assert torch.allclose(normals, torch.tensor([0.0, 0.0, -1.0]).expand_as(normals), atol=1e-6)
    # between the two squares layer 2 sees the side faces, in between in depth
    ring = (out.tri_id[0, 0, 1] >= 0) & ~inner
    assert torch.all((depth[ring] > 2.5) & (depth[ring] <= 3.5 + 1e-5))
    # there is no third surface
    assert torch.all(TorchRasterizer().render(cube(), front_camera(), SIZE, 3).tri_id[0, 0, 2] < 0)


def tetra_scene(dtype=torch.float64):
    verts = torch.tensor(
        [[-0.4, -0.3, 0.1], [0.45, -0.35, -0.05], [0.05, 0.45, 0.2], [0.02, 0.0, -0.45]],
        dtype=dtype,
    )
    faces = torch.tensor([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    cams = look_at(torch.tensor([[0.3, 0.4, 2.0], [-1.5, 0.3, 1.2]], dtype=dtype), fov_deg=FOV)
    return Mesh(verts, faces), cams


def test_interpolation_gradients_match_finite_differences():
    mesh, cams = tetra_scene()
    renderer = TorchRasterizer()
    size = 24
    packed, _, job = renderer.prepare(mesh, cams, size, 2)
    ids = renderer.rasterize(job)
    assert (ids >= 0).sum() > 100
    cams64 = broadcast_cameras(cams, 1)

    generator = torch.Generator().manual_seed(0)
    weights = [
        torch.randn(shape, generator=generator, dtype=torch.float64)
        for shape in (ids.shape, ids.shape, (*ids.shape, 3), (*ids.shape, 3))
    ]

    def loss(verts):
        p = pack_meshes([Mesh(verts, mesh.faces)])
        out = interpolate(p, project_packed(p, cams64, size), ids)
        buffers = (out.depth, out.mask, out.normal, out.bary)
        return sum((w * b).sum() for w, b in zip(weights, buffers, strict=True))

    verts = mesh.verts.clone().requires_grad_(True)
    loss(verts).backward()
    h = 1e-6
    numeric = torch.zeros_like(verts)
    with torch.no_grad():
        for i in range(verts.shape[0]):
            for j in range(3):
                step = torch.zeros_like(verts)
                step[i, j] = h
                numeric[i, j] = (loss(mesh.verts + step) - loss(mesh.verts - step)) / (2 * h)
    assert verts.grad.abs().max() > 1.0
    assert torch.allclose(verts.grad, numeric, rtol=1e-5, atol=1e-5)


def test_depth_loss_gradient_matches_finite_differences():
    mesh, cams = tetra_scene()
    renderer = TorchRasterizer()
    target = torch.linspace(1.5, 2.5, 24)[None, None, None, :, None]

    def loss(verts):
        out = renderer.render(Mesh(verts, mesh.faces), cams, 24, layers=2)
        hit = out.tri_id >= 0
        return ((out.depth - target) ** 2 * hit).sum(), out.tri_id

    verts = mesh.verts.clone().requires_grad_(True)
    value, ids = loss(verts)
    value.backward()
    direction = torch.randn(verts.shape, generator=torch.Generator().manual_seed(3))
    h = 1e-6
    with torch.no_grad():
        up, ids_up = loss(mesh.verts + h * direction)
        down, ids_down = loss(mesh.verts - h * direction)
    assert torch.equal(ids_up, ids) and torch.equal(ids_down, ids)
    numeric = (up - down) / (2 * h)
    analytic = (verts.grad * direction).sum()
    assert abs(float(numeric - analytic)) < 1e-5 * max(1.0, abs(float(analytic)))


def test_mask_loss_grows_a_square_towards_its_target():
    renderer = TorchRasterizer()
    cam = front_camera(2.0)
    target = renderer.render(square(0.44), cam, SIZE, layers=1).mask.detach()
    verts = square(0.4).verts.clone().requires_grad_(True)
    faces = square(0.4).faces
    optimiser = torch.optim.Adam([verts], lr=0.004)

    def area():
        return float(renderer.render(Mesh(verts.detach(), faces), cam, SIZE, 1).mask.sum())

    start, goal = area(), float(target.sum())
    for _ in range(20):
        mask = renderer.render(Mesh(verts, faces), cam, SIZE, layers=1).mask
        loss = (mask - target).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    end = area()
    assert goal > start * 1.15
    assert abs(goal - end) < 0.3 * (goal - start)
    half = verts.detach()[:, :2].abs()
    assert torch.all(half > 0.41)  # every corner moved outward


def test_antialiased_edge_follows_subpixel_motion():
    renderer = TorchRasterizer()
    cam = front_camera(2.0)
    areas = [float(renderer.render(square(h), cam, SIZE, 1).mask.sum()) for h in (0.4, 0.401)]
    f = 0.5 * SIZE / math.tan(math.radians(0.5 * FOV))
    expected = (2 * 0.401 * f / 2.0) ** 2 - (2 * 0.4 * f / 2.0) ** 2
    assert abs((areas[1] - areas[0]) - expected) < 0.25 * expected


def test_antialiased_area_of_slanted_triangles_is_their_exact_area():
    """Facing the camera, a triangle's image is its shape scaled by focal / distance, so its
    exact area in pixels is known; the soft mask must add up to it far better than the hard
    pixel count does (measured: 0.05% against 0.3% on average)."""
    renderer = TorchRasterizer()
    cam = look_at(torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64), fov_deg=FOV)
    base = torch.tensor([[-0.5, -0.4], [0.45, -0.2], [-0.1, 0.5]], dtype=torch.float64)
    soft, hard = [], []
    for k in range(8):
        t = 0.37 * k + 0.1
        turn = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        xy = 0.9 * base @ turn.T.double()
        verts = torch.cat([xy, torch.zeros(3, 1, dtype=torch.float64)], dim=1)
        out = renderer.render(Mesh(verts, torch.tensor([[0, 1, 2]])), cam, SIZE, layers=1)
        (ax, ay), (bx, by), (cx, cy) = (xy * focal() / 2.0).tolist()
        area = 0.5 * abs((bx - ax) * (cy - ay) - (cx - ax) * (by - ay))
        soft.append(abs(float(out.mask.sum()) - area) / area)
        hard.append(abs(int((out.tri_id >= 0).sum()) - area) / area)
    assert sum(soft) / 8 < 0.0015 and sum(soft) < 0.3 * sum(hard)


def test_packed_meshes_keep_their_own_ids_and_views():
    box = cube()
    ball = Mesh.from_trimesh(trimesh.creation.icosphere(2, radius=0.6))
    cams = look_at(torch.tensor([[0.0, 0.0, 3.0], [3.0, 0.5, 0.0]]), fov_deg=FOV)
    renderer = TorchRasterizer()
    both = renderer.render([box, ball], cams, 32, layers=2)
    assert both.tri_id.shape == (2, 2, 2, 32, 32)
    alone = renderer.render(ball, cams, 32, layers=2)
    assert torch.equal(both.tri_id[1], alone.tri_id[0])
    assert torch.equal(both.depth[1], alone.depth[0])
    assert int(both.tri_id[1].max()) < ball.num_faces
    # per-mesh cameras [B, K]: mesh 1 seen by camera 0 only
    per_mesh = renderer.render([box, ball], cams[torch.tensor([[1], [0]])], 32, layers=1)
    assert torch.equal(per_mesh.tri_id[1, 0, 0], both.tri_id[1, 0, 0])
    assert torch.equal(per_mesh.tri_id[0, 0, 0], both.tri_id[0, 1, 0])


def test_bad_camera_shape_and_layers():
    renderer = TorchRasterizer()
    cams = look_at(torch.tensor([[0.0, 0.0, 3.0]] * 3)).reshape(3, 1)
    with pytest.raises(MdError, match="do not fit 2 meshes"):
        renderer.render([cube(), cube()], cams, 16)
    with pytest.raises(MdError, match="layers"):
        renderer.render(cube(), cams[0], 16, layers=0)


def test_empty_mesh_renders_background():
    empty = Mesh(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64))
    out = TorchRasterizer().render([empty, cube()], front_camera(), 16, layers=2)
    assert torch.all(out.tri_id[0] == -1) and torch.all(out.mask[0] == 0)
    assert torch.all(out.depth[0] == BACKGROUND_DEPTH)
    assert (out.tri_id[1] >= 0).any()


def test_face_adjacency():
    ball = trimesh.creation.icosphere(1)
    faces = torch.as_tensor(ball.faces)
    adjacency = face_adjacency(faces)
    assert torch.all(adjacency >= 0)
    pairs = {tuple(sorted(p)) for p in ball.face_adjacency.tolist()}
    found = {tuple(sorted((f, int(n)))) for f in range(len(faces)) for n in adjacency[f]}
    assert found == pairs
    # edge j is opposite corner j: the neighbour shares corners j+1 and j+2
    f, j = 5, 1
    shared = {int(faces[f, (j + 1) % 3]), int(faces[f, (j + 2) % 3])}
    assert shared <= set(faces[adjacency[f, j]].tolist())
    open_quad = square(0.5).faces
    assert face_adjacency(open_quad).tolist() == [[-1, 1, -1], [-1, -1, 0]]
    assert torch.equal(face_adjacency(faces, num_verts=len(ball.vertices) + 7), adjacency)
    # an edge of three faces is non-manifold: no neighbour across it
    fan = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 1, 5]])
    assert face_adjacency(fan).tolist() == [[3, -1, -1], [-1, -1, -1], [-1, -1, -1], [-1, -1, 0]]


def test_silhouette_walk_gives_the_same_mask_with_and_without_compaction(monkeypatch):
    ball = trimesh.creation.icosphere(4, radius=0.5)
    verts = torch.as_tensor(ball.vertices, dtype=torch.float32)
    bump = torch.rand(len(verts), 1, generator=torch.Generator().manual_seed(3))
    bumpy = Mesh(verts * (1 + 0.08 * bump), torch.as_tensor(ball.faces))
    renderer = TorchRasterizer()
    cams = look_at(torch.tensor([[0.0, 0.0, 2.0], [1.5, 0.8, 0.6]]), fov_deg=FOV)
    packed, screen, job = renderer.prepare([bumpy, cube()], cams, 96, layers=2)
    ids = renderer.rasterize(job)
    compacted = silhouette_mask(packed, screen, ids, SILHOUETTE_STEPS)
    walk = antialias._walk_to_silhouette
    monkeypatch.setattr(
        antialias, "_walk_to_silhouette", lambda *a, compact: walk(*a, compact=False)
    )
    masked = silhouette_mask(packed, screen, ids, SILHOUETTE_STEPS)
    soft = (compacted > 0) & (compacted < 1)
    assert soft.sum() > 300  # the walk found many silhouette crossings
    assert torch.equal(compacted, masked)


def test_shade_lambertian():
    normal = torch.tensor([[[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]]])
    mask = torch.tensor([[[1.0, 1.0, 0.0]]])
    lights = torch.tensor([[0.0, 0.0, 0.8]])
    rgb = shade(normal, mask, lights=lights, ambient=0.1, albedo=(1.0, 1.0, 1.0))
    assert torch.allclose(rgb[0, 0, 0], torch.full((3,), 0.9))
    assert torch.allclose(rgb[0, 0, 1], torch.full((3,), 0.1))  # faces away: ambient only
    assert torch.allclose(rgb[0, 0, 2], torch.ones(3))  # background
    two_sided = shade(
        normal, mask, lights=lights, forward=torch.tensor([[0.0, 0.0, 1.0]]), ambient=0.1
    )
    assert torch.allclose(two_sided[0, 0, 0], two_sided[0, 0, 1])


def test_auto_renderer_asks_the_renderers():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert pick("renderer", "auto", cpu) == "warp"  # installed, runs on the CPU, ranked first
    if not torch.cuda.is_available():
        assert pick("renderer", "auto", cuda) == "torch"  # warp says it cannot run there
    assert pick("renderer", "torch", cpu) == "torch"
