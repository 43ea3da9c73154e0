"""The rasterizer backends: a brute-force reference, warp/torch parity, chunking, culling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from md_plugins.renderers.torch_rasterizer import (
    TorchRasterConfig,
    TorchRasterizer,
    _chunks,
    _instances,
)
from md_plugins.renderers.warp_rasterizer import WarpRasterizer
from mdcore.geometry.mesh import Mesh
from mdcore.registry import Registry
from mdcore.render.cameras import look_at, random_cameras


def random_meshes(seed: int) -> list[Mesh]:
    """A bumpy sphere (closed, small triangles) and a soup of intersecting big triangles."""
    g = torch.Generator().manual_seed(seed)
    ball = trimesh.creation.icosphere(3, radius=0.45)
    verts = torch.as_tensor(np.array(ball.vertices), dtype=torch.float32)
    verts = verts * (1 + 0.1 * torch.rand(verts.shape[0], 1, generator=g))
    soup = torch.rand(40 * 3, 3, generator=g) - 0.5
    return [
        Mesh(verts, torch.as_tensor(np.array(ball.faces))),
        Mesh(soup, torch.arange(120).reshape(40, 3)),
    ]


def brute_force_ids(screen: np.ndarray, faces: np.ndarray, height: int, width: int):
    """Nearest and second-nearest face per pixel centre of one view, in float64."""
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    best = np.full((2, height, width), np.inf)
    ids = np.full((2, height, width), -1)
    depths = []
    for a, b, c in screen[faces]:

        def edge(u, v):
            return (u[0] - xs) * (v[1] - ys) - (u[1] - ys) * (v[0] - xs)

        e = np.stack([edge(b, c), edge(c, a), edge(a, b)])
        area = e.sum(0)
        inside = (np.all(e >= 0, 0) | np.all(e <= 0, 0)) & (area != 0)
        inverse = (e[0] / a[2] + e[1] / b[2] + e[2] / c[2]) / np.where(area == 0, 1, area)
        depths.append(np.where(inside, 1.0 / np.where(inside, inverse, 1.0), np.inf))
    depths = np.stack(depths)  # [F, H, W]
    ids[0] = np.where(np.isfinite(depths.min(0)), depths.argmin(0), -1)
    best[0] = depths.min(0)
    behind = np.where(depths > best[0] * (1 + 2.0**-13), depths, np.inf)
    ids[1] = np.where(np.isfinite(behind.min(0)), behind.argmin(0), -1)
    return ids


@pytest.mark.parametrize("backend", [TorchRasterizer, WarpRasterizer])
def test_matches_brute_force(backend):
    meshes = random_meshes(1)
    cams = random_cameras(2, radius=1.5, generator=torch.Generator().manual_seed(2))
    renderer = backend()
    packed, _, job = renderer.prepare(meshes[1], cams, (24, 32), 2)
    ids = renderer.rasterize(job)[0].numpy()  # [K, L, H, W]
    for k in range(2):
        reference = brute_force_ids(job.screen[k].double().numpy(), packed.faces.numpy(), 24, 32)
        assert (reference[0] >= 0).sum() > 200 and (reference[1] >= 0).sum() > 100
        assert (ids[k] == reference).mean() >= 0.995


def test_warp_and_torch_agree():
    meshes = random_meshes(3)
    cams = random_cameras(6, radius=1.5, generator=torch.Generator().manual_seed(4)).reshape(2, 3)
    a = TorchRasterizer().render(meshes, cams, 64, layers=2)
    b = WarpRasterizer().render(meshes, cams, 64, layers=2)
    assert (a.tri_id >= 0).float().mean() > 0.3
    same = a.tri_id == b.tri_id
    assert same.float().mean() >= 0.995
    assert torch.equal(a.depth[same], b.depth[same])
    assert torch.equal(a.normal[same], b.normal[same])


def test_torch_chunks_give_the_same_result():
    meshes = random_meshes(5)
    cams = random_cameras(2, generator=torch.Generator().manual_seed(6))
    whole = TorchRasterizer().render(meshes, cams, 48, layers=3)
    chunked = TorchRasterizer(config=TorchRasterConfig(max_candidates=3000))
    _, _, job = chunked.prepare(meshes, cams, 48, 3)
    spans = _chunks(_instances(job), 3000)
    assert len(spans) > 3 and all(n <= 3000 + 48 * 48 for _, _, n in spans)
    assert torch.equal(chunked.render(meshes, cams, 48, layers=3).tri_id, whole.tri_id)


@pytest.mark.parametrize("backend", [TorchRasterizer, WarpRasterizer])
def test_triangles_crossing_the_near_plane_are_dropped(backend):
    cam = look_at(torch.tensor([[0.0, 0.0, 1.0]]))
    verts = torch.tensor([[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 1.5]])
    across = Mesh(verts, torch.tensor([[0, 1, 3]]))  # corner 3 is behind the camera
    ahead = Mesh(verts, torch.tensor([[0, 1, 2]]))
    renderer = backend()
    assert torch.all(renderer.render(across, cam, 16, 1).tri_id < 0)
    assert (renderer.render(ahead, cam, 16, 1).tri_id >= 0).sum() > 4


@pytest.mark.parametrize("backend", [TorchRasterizer, WarpRasterizer])
def test_fragments_beyond_the_far_plane_are_not_drawn(backend):
    cam = look_at(torch.tensor([[0.0, 0.0, 3.0]]), far=2.9)
    square = torch.tensor([[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    renderer = backend()
    beyond = renderer.render(Mesh(square, faces), cam, 16, 1)  # at depth 3
    assert torch.all(beyond.tri_id < 0)
    near = square + torch.tensor([0.0, 0.0, 0.2])  # at depth 2.8
    assert (renderer.render(Mesh(near, faces), cam, 16, 1).tri_id >= 0).sum() > 4


def test_renderers_are_registered():
    registry = Registry(builtins=True, entry_points=False)
    assert {"torch", "warp"} <= set(registry.names("renderer"))
    assert isinstance(registry.get("renderer", "torch")(device="cpu"), TorchRasterizer)
    assert WarpRasterizer.supports("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_render_matches_cpu_with_gradients():
    meshes = random_meshes(7)
    cams = random_cameras(3, radius=1.6, generator=torch.Generator().manual_seed(8))
    results = []
    for device in ("cpu", "cuda"):
        # a fresh leaf per device: .to('cpu') would return the mesh's own tensor
        verts = [m.verts.detach().to(device, copy=True).requires_grad_(True) for m in meshes]
        out = TorchRasterizer(device).render(
            [Mesh(v, m.faces.to(device)) for v, m in zip(verts, meshes, strict=True)], cams, 48
        )
        (out.depth.square().sum() + out.mask.sum()).backward()
        results.append((out, [v.grad.cpu() for v in verts]))
    (cpu, cpu_grad), (gpu, gpu_grad) = results
    same = gpu.tri_id.cpu() == cpu.tri_id
    assert same.float().mean() > 0.999
    assert torch.allclose(gpu.depth.cpu()[same], cpu.depth[same], atol=1e-4)
    for a, b in zip(cpu_grad, gpu_grad, strict=True):
        assert (a - b).norm() <= 1e-3 * a.norm() + 1e-4
