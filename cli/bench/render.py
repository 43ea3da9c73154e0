"""``md bench render``: time the rasterizer backends on one scene per triangle count.

The scene is eight overlapping, slightly perturbed UV spheres (a 2x2x2 grid), so every view
has a depth complexity of about four and a second layer worth peeling.
"""

from __future__ import annotations

import math
import re
import statistics
import sys
import time

import click
import torch
from tqdm import tqdm

import mdcore
from md_cli.bench.table import Measured, measured_table, median_ms, sync
from md_cli.options import ManyValues, device_option
from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import Renderer
from mdcore.render.cameras import fixed_cameras

_COUNT = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*$")


def parse_count(text: str) -> int:
    """``"10k"`` -> 10000, ``"1.5m"`` -> 1500000, ``"2000"`` -> 2000."""
    match = _COUNT.match(text)
    if match is None or float(match.group(1)) <= 0:
        raise MdError(f"--tris {text!r} is not a count; write e.g. 10000, 10k, 100k or 1m")
    factor = {"": 1, "k": 1_000, "m": 1_000_000}[match.group(2).lower()]
    return max(1, round(float(match.group(1)) * factor))


def uv_sphere(rings: int, centre: tuple[float, float, float], radius: float) -> Mesh:
    """A closed UV sphere with ``rings`` latitude bands and ``2 * rings`` longitudes:
    ``4 * rings * (rings - 1)`` faces, wound outward."""
    segments = 2 * rings
    theta = torch.arange(1, rings) * (math.pi / rings)
    phi = torch.arange(segments) * (2 * math.pi / segments)
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    ring = torch.stack([t.sin() * p.cos(), t.cos(), t.sin() * p.sin()], dim=-1).reshape(-1, 3)
    verts = torch.cat([torch.tensor([[0.0, 1.0, 0.0]]), ring, torch.tensor([[0.0, -1.0, 0.0]])])
    j = torch.arange(segments)
    k = (j + 1) % segments
    faces = [torch.stack([torch.zeros_like(j), 1 + k, 1 + j], dim=-1)]
    for i in range(rings - 2):
        a, b = 1 + i * segments + j, 1 + i * segments + k
        c, d = a + segments, b + segments
        faces += [torch.stack([a, b, d], dim=-1), torch.stack([a, d, c], dim=-1)]
    last = verts.shape[0] - 1
    base = 1 + (rings - 2) * segments
    faces.append(torch.stack([torch.full_like(j, last), base + j, base + k], dim=-1))
    return Mesh(verts * radius + torch.tensor(centre), torch.cat(faces))


def bench_mesh(triangles: int, seed: int = 0) -> Mesh:
    """About ``triangles`` faces: eight overlapping radius-0.3 spheres, radially perturbed."""
    rings = max(3, round(math.sqrt(triangles / 32 + 0.25) + 0.5))
    generator = torch.Generator().manual_seed(seed)
    verts, faces, offset = [], [], 0
    for x in (-0.22, 0.22):
        for y in (-0.22, 0.22):
            for z in (-0.22, 0.22):
                sphere = uv_sphere(rings, (x, y, z), 0.3)
                centre = torch.tensor([x, y, z])
                bump = 1.0 + 0.02 * torch.rand(sphere.num_verts, 1, generator=generator)
                verts.append(centre + (sphere.verts - centre) * bump)
                faces.append(sphere.faces + offset)
                offset += sphere.num_verts
    return Mesh(torch.cat(verts), torch.cat(faces))


def _backward_ms(renderer: Renderer, mesh: Mesh, cameras, size, layers, device, warmup, repeats):
    verts = mesh.verts.detach().requires_grad_(True)
    graded = Mesh(verts, mesh.faces)
    times = []
    for i in range(warmup + repeats):
        out = renderer.render(graded, cameras, size, layers)
        loss = out.depth.sum() + out.mask.sum() + out.normal.sum()
        sync(device)
        start = time.perf_counter()
        loss.backward()
        sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - start)
        verts.grad = None
    return statistics.median(times) * 1e3


def time_backend(
    name: str,
    mesh: Mesh,
    size: int,
    *,
    views: int,
    layers: int,
    device: torch.device,
    warmup: int,
    repeats: int,
) -> Measured:
    row = Measured({"tris": str(mesh.num_faces), "size": str(size), "backend": name})
    row.labels["device"] = str(device)
    try:
        renderer: Renderer = mdcore.get("renderer", name)(device=device)
        cameras = fixed_cameras(views, device=device)
        _, _, job = renderer.prepare(mesh, cameras, size, layers)
        renderer.rasterize(job)
    except MdError as exc:
        return row.skip(exc)
    row.values["raster ms"] = median_ms(lambda: renderer.rasterize(job), device, warmup, repeats)
    row.values["forward ms"] = median_ms(
        lambda: renderer.render(mesh, cameras, size, layers), device, warmup, repeats
    )
    row.values["backward ms"] = _backward_ms(
        renderer, mesh, cameras, size, layers, device, warmup, repeats
    )
    return row


def format_table(rows: list[Measured]) -> str:
    """One line per row; warp/torch is the forward-time ratio of the two on the same scene."""
    forward = {
        (r.labels["tris"], r.labels["size"], r.labels["backend"]): r.values.get("forward ms")
        for r in rows
    }

    def ratio(row: Measured) -> str:
        scene = (row.labels["tris"], row.labels["size"])
        warp, base = forward.get((*scene, "warp")), forward.get((*scene, "torch"))
        return f"{warp / base:.2f}" if row.labels["backend"] == "warp" and warp and base else ""

    formats = {"raster ms": ".1f", "forward ms": ".1f", "backward ms": ".1f"}
    return measured_table(rows, formats, ("warp/torch", ratio))


@click.command("render")
@click.option(
    "--tris",
    cls=ManyValues,
    default=("10k", "100k"),
    show_default=True,
    help="approximate triangle counts: 10000, 10k, 1m ...",
)
@click.option(
    "--size",
    "sizes",
    cls=ManyValues,
    type=click.IntRange(min=8),
    default=(256, 512),
    show_default=True,
    help="image sizes (square).",
)
@click.option(
    "--backend",
    "backends",
    cls=ManyValues,
    default=("torch", "warp"),
    show_default=True,
    help="registered renderer names.",
)
@device_option
@click.option("--views", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--layers", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--warmup", type=click.IntRange(min=0), default=1, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True)
def command(
    tris: tuple[str, ...],
    sizes: tuple[int, ...],
    backends: tuple[str, ...],
    device,
    views: int,
    layers: int,
    warmup: int,
    repeats: int,
) -> None:
    """Time the renderers: milliseconds per batch of VIEWS views x LAYERS layers.

    raster ms is visibility alone (the backend's part); forward ms is a whole render()
    (projection, visibility, shared interpolation and silhouette antialiasing); backward ms
    is the backward pass of a loss on depth, mask and normals through the shared
    interpolation. Each is the median of --repeats calls after --warmup calls, CUDA
    synchronised. warp/torch is the forward-time ratio (below 1: warp is faster).

    \b
    Example:
      md bench render --tris 10k 100k --size 256 512 --backend torch warp
      md bench render --tris 1m --size 512 --device cuda --repeats 20
    """
    torch_device = device
    counts = [parse_count(t) for t in tris]
    for name in backends:
        mdcore.get("renderer", name)  # an unknown name fails before any timing
    rows: list[Measured] = []
    total = len(counts) * len(sizes) * len(backends)
    with tqdm(total=total, desc="bench render", file=sys.stderr, leave=False) as bar:
        for count in counts:
            mesh = bench_mesh(count).to(torch_device)
            for size in sizes:
                for name in backends:
                    bar.set_postfix_str(f"{mesh.num_faces} tris {size}px {name}")
                    rows.append(
                        time_backend(
                            name,
                            mesh,
                            size,
                            views=views,
                            layers=layers,
                            device=torch_device,
                            warmup=warmup,
                            repeats=repeats,
                        )
                    )
                    bar.update()
    click.echo(format_table(rows))
