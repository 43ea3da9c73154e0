"""The differentiable half of rendering, shared by every rasterizer backend.

A backend only decides visibility: which triangle covers each pixel centre in each depth layer
(:meth:`Renderer.rasterize`, run without autograd). Everything that carries gradients —
perspective-correct barycentrics, depth, normals and the antialiased silhouette mask — is
recomputed here from the vertex positions for those triangle ids (:func:`interpolate`), so the
gradients are the same whichever backend ran. See docs/rendering.md.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdcore.cameras import Cameras, Size, image_size
from mdcore.errors import MdError
from mdcore.mesh import Mesh

#: depth written where no surface is seen (the paper's constant)
BACKGROUND_DEPTH = 20.0

#: visibility key of an empty pixel: ``(depth_q << 32) | face`` never reaches it
KEY_NONE = torch.iinfo(torch.int64).max

#: layer l+1 starts this relative depth gap (2**-13, about 1.2e-4) behind layer l, so the
#: surface already peeled (and its neighbours at a shared edge) is not found again
PEEL_SHIFT = 13

#: how many triangles the silhouette search walks through between two pixel centres
SILHOUETTE_STEPS = 6

#: directions towards the lights (length = intensity), world space
DEFAULT_LIGHTS = ((0.45, 0.75, 0.55), (-0.5, 0.25, -0.45), (0.0, -0.5, 0.2))


@dataclass(eq=False)
class RenderOutput:
    """Per-pixel render buffers, leading dims [B, K, L] (mesh, view, depth layer).

    :ivar mask: [B, K, L, H, W] coverage in [0, 1]; antialiased at silhouettes (differentiable).
    :ivar depth: [B, K, L, H, W] view depth, ``BACKGROUND_DEPTH`` where nothing is seen.
    :ivar normal: [B, K, L, H, W, 3] world-space unit face normal, 0 on background.
    :ivar tri_id: [B, K, L, H, W] int64 face index into that mesh's faces, -1 on background.
    :ivar bary: [B, K, L, H, W, 3] perspective-correct barycentrics, 0 on background.
    """

    mask: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    tri_id: torch.Tensor
    bary: torch.Tensor


@dataclass(eq=False)
class PackedMeshes:
    """B meshes concatenated into one vertex and one face list (face indices offset).

    :ivar verts: [V, 3] all vertices.
    :ivar faces: [F, 3] int64 indices into ``verts``.
    :ivar face_mesh: [F] int64 mesh of each face.
    :ivar vert_offsets: B + 1 vertex offsets (host ints).
    :ivar face_offsets: [B + 1] int64 face offsets.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    face_mesh: torch.Tensor
    vert_offsets: list[int]
    face_offsets: torch.Tensor

    @property
    def num_meshes(self) -> int:
        return len(self.vert_offsets) - 1


def pack_meshes(meshes: Sequence[Mesh], device: torch.device | str | None = None) -> PackedMeshes:
    """Concatenate ``meshes`` (vertices keep their autograd history)."""
    if not meshes:
        raise MdError("nothing to render: pass at least one mesh")
    device = torch.device(device) if device is not None else meshes[0].verts.device
    dtype = meshes[0].verts.dtype if meshes[0].verts.is_floating_point() else torch.float32
    vert_offsets, face_offsets = [0], [0]
    verts, faces, face_mesh = [], [], []
    for b, mesh in enumerate(meshes):
        verts.append(mesh.verts.to(device=device, dtype=dtype))
        faces.append(mesh.faces.to(device=device, dtype=torch.int64) + vert_offsets[-1])
        face_mesh.append(torch.full((mesh.num_faces,), b, dtype=torch.int64, device=device))
        vert_offsets.append(vert_offsets[-1] + mesh.num_verts)
        face_offsets.append(face_offsets[-1] + mesh.num_faces)
    return PackedMeshes(
        torch.cat(verts).reshape(-1, 3),
        torch.cat(faces).reshape(-1, 3),
        torch.cat(face_mesh),
        vert_offsets,
        torch.tensor(face_offsets, dtype=torch.int64, device=device),
    )


@dataclass(frozen=True, eq=False)
class RasterJob:
    """What a backend needs to decide visibility; image ``n = b * views + k``.

    :ivar screen: [K, V, 3] float32 ``(x_pixel, y_pixel, depth)`` of every packed vertex in
        view k of its own mesh, detached and contiguous.
    :ivar faces: [F, 3] int64 packed faces.
    :ivar face_mesh: [F] int64 mesh of each face.
    """

    screen: torch.Tensor
    faces: torch.Tensor
    face_mesh: torch.Tensor
    num_meshes: int
    views: int
    height: int
    width: int
    layers: int
    near: float
    far: float

    @property
    def num_pixels(self) -> int:
        """Pixels of all images of one layer, ``B * K * H * W``."""
        return self.num_meshes * self.views * self.height * self.width

    @property
    def depth_scale(self) -> float:
        """Power of two turning a depth in [0, far] into an integer of at most 2**30, so that
        rounding can never carry a quantised depth into the key's sign bit."""
        return 2.0 ** math.floor(math.log2(2**30 / self.far))


def no_threshold(job: RasterJob) -> torch.Tensor:
    """[B*K*H*W] int64 threshold of the first layer: every fragment passes."""
    return torch.full((job.num_pixels,), -1, dtype=torch.int64, device=job.screen.device)


def peel_threshold(keys: torch.Tensor) -> torch.Tensor:
    """Depth-key threshold of the next layer from this layer's keys (same shape, int64).

    A fragment of quantised depth ``q`` enters the next layer only if ``q > threshold``; empty
    pixels get a threshold no fragment exceeds.
    """
    q = keys >> 32
    return q + (q >> PEEL_SHIFT)


def keys_to_ids(keys: torch.Tensor) -> torch.Tensor:
    """Packed face ids (-1 where empty) from visibility keys."""
    return torch.where(keys == KEY_NONE, -1, keys & 0xFFFFFFFF)


class Renderer(ABC):
    """Front end every backend shares: pack, project, ask :meth:`rasterize`, interpolate.

    :param device: render there (meshes and cameras are moved); ``None`` renders on the
        device of the first mesh.
    """

    name = "renderer"

    def __init__(self, device: torch.device | str | None = None) -> None:
        self.device = torch.device(device) if device is not None else None

    @abstractmethod
    def rasterize(self, job: RasterJob) -> torch.Tensor:
        """Visibility only: [B, K, L, H, W] int64 packed face id per pixel centre, -1 empty.

        Layer 0 holds the nearest fragment per pixel (smallest ``(depth_q << 32) | face``);
        layer l+1 the nearest one with ``depth_q > peel_threshold(layer l)``.
        """

    def prepare(
        self,
        meshes: Mesh | Sequence[Mesh],
        cameras: Cameras,
        size: Size,
        layers: int = 2,
    ) -> tuple[PackedMeshes, torch.Tensor, RasterJob]:
        """Pack and project: ``(packed, screen [K, V, 3] with autograd, job)``."""
        meshes = [meshes] if isinstance(meshes, Mesh) else list(meshes)
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise MdError(f"layers must be a positive integer, got {layers!r}")
        height, width = image_size(size)
        device = self.device if self.device is not None else meshes[0].verts.device
        packed = pack_meshes(meshes, device)
        cams = broadcast_cameras(cameras, packed.num_meshes).to(device, packed.verts.dtype)
        screen = project_packed(packed, cams, (height, width))
        job = RasterJob(
            screen=screen.detach().float().contiguous(),
            faces=packed.faces,
            face_mesh=packed.face_mesh,
            num_meshes=packed.num_meshes,
            views=int(cams.shape[1]),
            height=height,
            width=width,
            layers=layers,
            near=cams.near,
            far=cams.far,
        )
        return packed, screen, job

    def render(
        self,
        meshes: Mesh | Sequence[Mesh],
        cameras: Cameras,
        size: Size,
        layers: int = 2,
    ) -> RenderOutput:
        """Render B meshes from K views each into L depth layers.

        :param meshes: one mesh or B meshes (of any sizes).
        :param cameras: shape [K] (shared by all meshes) or [B, K].
        :param size: ``H`` (square) or ``(H, W)``.
        :param layers: depth layers L (depth peeling), at least 1.
        """
        packed, screen, job = self.prepare(meshes, cameras, size, layers)
        with torch.no_grad():
            ids = self.rasterize(job)
        return interpolate(packed, screen, ids)


def broadcast_cameras(cameras: Cameras, num_meshes: int) -> Cameras:
    """Cameras of shape [B, K] from [K] (shared) or [B, K]."""
    shape = tuple(cameras.shape)
    if len(shape) == 1:
        return cameras.expand(num_meshes, shape[0])
    if len(shape) == 2 and shape[0] == num_meshes:
        return cameras
    raise MdError(
        f"cameras of shape {list(shape)} do not fit {num_meshes} meshes: pass [K] cameras "
        f"shared by all meshes or [{num_meshes}, K]"
    )


def project_packed(packed: PackedMeshes, cameras: Cameras, size: Size) -> torch.Tensor:
    """[K, V, 3] ``(x_pixel, y_pixel, depth)`` of every vertex in each view of its own mesh.

    :param cameras: shape [B, K].
    """
    offsets = packed.vert_offsets
    parts = [
        cameras[b].project(packed.verts[offsets[b] : offsets[b + 1]], size)
        for b in range(packed.num_meshes)
    ]
    return torch.cat(parts, dim=1)


def edge_function(a: torch.Tensor, b: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Twice the signed area of (p, a, b), written so that swapping a, b negates it exactly.

    :param a, b, p: [..., >=2] screen points (only x, y are read).
    """
    return (a[..., 0] - p[..., 0]) * (b[..., 1] - p[..., 1]) - (a[..., 1] - p[..., 1]) * (
        b[..., 0] - p[..., 0]
    )


def face_adjacency(faces: torch.Tensor) -> torch.Tensor:
    """[F, 3] int64 face across the edge opposite each corner; -1 at boundary or non-manifold.

    Edge j of a face joins its corners j+1 and j+2.
    """
    num = faces.shape[0]
    if num == 0:
        return torch.empty(0, 3, dtype=torch.int64, device=faces.device)
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    base = int(faces.max()) + 1
    key = torch.minimum(a, b) * base + torch.maximum(a, b)
    sorted_key, order = torch.sort(key)
    new_run = torch.ones_like(sorted_key, dtype=torch.bool)
    new_run[1:] = sorted_key[1:] != sorted_key[:-1]
    run = torch.cumsum(new_run, 0) - 1
    pair = (torch.bincount(run)[run] == 2) & ~new_run  # second half-edge of a 2-face edge
    second = order[pair]
    first = order[pair.nonzero()[:, 0] - 1]
    adjacency = torch.full((3 * num,), -1, dtype=torch.int64, device=faces.device)
    adjacency[first] = second // 3
    adjacency[second] = first // 3
    return adjacency.reshape(num, 3)


def corner_edges(corners: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """[P, 3] edge functions at p of the three edges of each triangle; edge j joins corners
    j+1 and j+2 (the :func:`edge_function` expression, all three edges at once).

    :param corners: [P, 3, >=2] screen corners.
    :param p: [P, 2] points.
    """
    u = corners.roll(-1, dims=1)[..., :2] - p[:, None]
    w = corners.roll(-2, dims=1)[..., :2] - p[:, None]
    return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]


def interpolate(
    packed: PackedMeshes,
    screen: torch.Tensor,
    tri_id: torch.Tensor,
    *,
    silhouette_steps: int = SILHOUETTE_STEPS,
) -> RenderOutput:
    """Differentiable buffers for given visibility.

    :param packed: the meshes; gradients flow to ``packed.verts``.
    :param screen: [K, V, 3] projected vertices (:func:`project_packed`), with autograd.
    :param tri_id: [B, K, L, H, W] int64 packed face ids, -1 empty (a backend's result).
    :param silhouette_steps: triangles walked to find a silhouette edge between two pixels.
    """
    num_meshes, views, layers, height, width = tri_id.shape
    lead = (num_meshes, views, layers, height, width)
    flat = tri_id.reshape(-1)
    pixel = (flat >= 0).nonzero()[:, 0]
    tri = flat[pixel]
    view = pixel // (width * height * layers) % views
    # flat row gathers: much faster than 2-D advanced indexing on the CPU
    corner_rows = (view[:, None] * screen.shape[1] + packed.faces.index_select(0, tri)).reshape(-1)
    corners = screen.reshape(-1, 3).index_select(0, corner_rows).reshape(-1, 3, 3)  # [P, 3, 3]
    edges = corner_edges(corners, _pixel_centres(pixel, width, height, screen.dtype))
    weight = edges / (edges.sum(dim=-1, keepdim=True) * corners[..., 2])
    inverse_depth = weight.sum(dim=-1, keepdim=True)
    normal = face_normals(packed.verts, packed.faces).index_select(0, tri)
    values = torch.cat([1.0 / inverse_depth, weight / inverse_depth, normal], dim=-1)
    dense = torch.zeros(flat.numel(), 7, dtype=screen.dtype, device=flat.device)
    dense[:, 0] = BACKGROUND_DEPTH
    dense = dense.index_put((pixel,), values)

    first_face = packed.face_offsets[:num_meshes].reshape(-1, 1, 1, 1, 1)
    return RenderOutput(
        mask=silhouette_mask(packed, screen, tri_id, silhouette_steps),
        depth=dense[:, 0].reshape(lead),
        normal=dense[:, 4:].reshape(*lead, 3),
        tri_id=torch.where(tri_id >= 0, tri_id - first_face, -1),
        bary=dense[:, 1:4].reshape(*lead, 3),
    )


def face_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """[F, 3] unit normals, right-handed in the face's corner order (outward for CCW faces)."""
    v = verts[faces]
    n = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(verts.dtype).tiny)


def silhouette_mask(
    packed: PackedMeshes, screen: torch.Tensor, tri_id: torch.Tensor, steps: int
) -> torch.Tensor:
    """[B, K, L, H, W] coverage: 1 on covered pixels, moved by analytic edge antialiasing.

    For each pair of horizontal or vertical neighbours of which exactly one, p, is covered
    in that layer, walk from p's triangle along the segment towards q until the segment
    leaves the surface across a silhouette edge (a boundary edge, or one whose neighbour faces
    the other way in that view). With alpha in [0, 1] the crossing along p -> q and 1-pixel
    box filters, p keeps ``min(1, alpha + 0.5)`` and q gains ``max(0, alpha - 0.5)``. Each edge
    serves one kind of pair only: horizontal pairs for steep edges (|dy| >= |dx|), vertical
    pairs for the others. Pairs where no silhouette edge is found within ``steps`` triangles
    keep the hard value.
    """
    height, width = tri_id.shape[-2:]
    views, layers = tri_id.shape[1:3]
    covered = tri_id >= 0
    coverage = covered.to(screen.dtype).reshape(-1)
    starts = []
    for dim in (-1, -2):  # horizontal pairs (x, x+1), then vertical pairs (y, y+1)
        size = covered.shape[dim]
        lead = torch.zeros_like(covered)
        lead.narrow(dim, 0, size - 1).copy_(
            covered.narrow(dim, 0, size - 1) != covered.narrow(dim, 1, size - 1)
        )
        starts.append(lead.reshape(-1).nonzero()[:, 0])
    first = torch.cat(starts)
    if first.numel() == 0:
        return coverage.reshape(tri_id.shape)
    vertical = torch.arange(first.numel(), device=first.device) >= starts[0].numel()
    second = first + torch.where(vertical, width, 1)
    first_covered = coverage[first] > 0
    inside = torch.where(first_covered, first, second)
    outside = torch.where(first_covered, second, first)
    view = inside // (width * height * layers) % views
    p = _pixel_centres(inside, width, height, screen.dtype)
    q = _pixel_centres(outside, width, height, screen.dtype)
    with torch.no_grad():
        face, edge, found = _walk_to_silhouette(
            screen.detach(),
            packed.faces,
            face_adjacency(packed.faces),
            view,
            tri_id.reshape(-1)[inside],
            p,
            q,
            steps,
        )
    ends = packed.faces[face[:, None], torch.stack([(edge + 1) % 3, (edge + 2) % 3], dim=-1)]
    segment = screen[view[:, None], ends]  # [P, 2, 3]: the crossed edge a -> b
    with torch.no_grad():
        delta = (segment[:, 1] - segment[:, 0]).abs()
        keep = found & ((delta[:, 1] >= delta[:, 0]) != vertical)
    segment, p, q = segment[keep], p[keep], q[keep]
    a, b = segment[:, 0], segment[:, 1]
    e_p = edge_function(a, b, p)
    e_q = edge_function(a, b, q)
    alpha = e_p / (e_p - e_q)
    coverage = coverage.index_add(0, inside[keep], -torch.relu(0.5 - alpha))
    coverage = coverage.index_add(0, outside[keep], torch.relu(alpha - 0.5))
    return coverage.clamp(0.0, 1.0).reshape(tri_id.shape)


def _pixel_centres(index: torch.Tensor, width: int, height: int, dtype) -> torch.Tensor:
    """[P, 2] pixel-centre coordinates of flat pixel indices."""
    x = (index % width).to(dtype) + 0.5
    y = (index // width % height).to(dtype) + 0.5
    return torch.stack([x, y], dim=-1)


def _walk_to_silhouette(
    screen: torch.Tensor,
    faces: torch.Tensor,
    adjacency: torch.Tensor,
    view: torch.Tensor,
    face: torch.Tensor,
    p: torch.Tensor,
    q: torch.Tensor,
    steps: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Follow segments p -> q across faces to the first silhouette edge.

    Each step works on the segments still walking only (most stop in the first step), with
    flat row gathers: 2-D advanced indexing is several times slower on the CPU.

    :returns: ``(face, edge, found)``, each [P]: the face whose edge ``edge`` (opposite that
        corner) is crossed, and whether one was found.
    """
    num_verts = screen.shape[1]
    xy = screen[..., :2].reshape(-1, 2)
    flat_adjacency = adjacency.reshape(-1)

    def edges_and_orientation(rows: torch.Tensor, current: torch.Tensor):
        """[A, 2, 3] edge functions at p and q, and [A, 1] orientation (+-1, 0 degenerate)."""
        corner = view[rows, None] * num_verts + faces.index_select(0, current)
        c = xy.index_select(0, corner.reshape(-1)).reshape(-1, 1, 3, 2)
        d = c - ends.index_select(0, rows)  # [A, 2 (p, q), 3, 2]
        u, w = d.roll(-1, dims=2), d.roll(-2, dims=2)  # corners j+1, j+2 of edge j
        e = u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
        # the three edge functions sum to twice the signed area wherever the point is
        return e, torch.sign(e[:, 0].sum(dim=-1, keepdim=True))

    ends = torch.stack([p, q], dim=1)[:, :, None, :]  # [P, 2 (p, q), 1, 2]
    count = face.shape[0]
    out_face = face.clone()
    out_edge = torch.zeros(count, dtype=torch.int64, device=face.device)
    found = torch.zeros(count, dtype=torch.bool, device=face.device)
    rows = torch.arange(count, device=face.device)  # the segments still walking
    current = face
    entered = torch.zeros(count, 1, dtype=screen.dtype, device=face.device)
    e, orientation = edges_and_orientation(rows, current)
    for _ in range(steps):
        e = e * orientation[:, None]  # >= 0 inside
        fall = e[:, 0] - e[:, 1]  # > 0 for the edges the segment leaves through
        alpha = torch.where(fall > 0, e[:, 0] / fall, torch.inf)
        exit_alpha, exit_edge = torch.maximum(alpha, entered).min(dim=-1)
        lost = exit_alpha >= 1.0  # the face reaches q: no crossing to find
        neighbour = flat_adjacency[current * 3 + exit_edge]
        following = neighbour.clamp_min(0)
        e, next_orientation = edges_and_orientation(rows, following)
        silhouette = (neighbour < 0) | (next_orientation != orientation)[:, 0]
        hit = silhouette & ~lost
        # rows are distinct, so these are plain scatters; one host sync per step (nonzero)
        out_face[rows] = torch.where(hit, current, out_face[rows])
        out_edge[rows] = torch.where(hit, exit_edge, out_edge[rows])
        found[rows] = found[rows] | hit
        walking = (~(silhouette | lost)).nonzero()[:, 0]
        if walking.numel() == 0:
            break
        rows, current = rows[walking], following[walking]
        e, orientation = e[walking], next_orientation[walking]
        entered = exit_alpha[walking, None]
    return out_face, out_edge, found


def shade(
    normal: torch.Tensor,
    mask: torch.Tensor,
    *,
    lights: torch.Tensor | None = None,
    forward: torch.Tensor | None = None,
    ambient: float = 0.25,
    albedo: Sequence[float] = (0.78, 0.8, 0.84),
    background: float = 1.0,
) -> torch.Tensor:
    """Lambertian shading of world normals under fixed directional lights.

    :param normal: [*S, H, W, 3] unit normals (a :class:`RenderOutput` layer).
    :param mask: [*S, H, W] coverage; blends with a flat ``background``.
    :param lights: [M, 3] or [*S, M, 3] directions towards the lights, length = intensity;
        default ``DEFAULT_LIGHTS``.
    :param forward: [*S, 3] viewing directions; when given, normals facing away from the
        camera are flipped (two-sided lighting, so open meshes show their inside lit).
    :returns: [*S, H, W, 3] RGB in [0, 1], differentiable in ``normal`` and ``mask``.
    """
    if lights is None:
        lights = torch.tensor(DEFAULT_LIGHTS)
    lights = lights.to(device=normal.device, dtype=normal.dtype)
    if forward is not None:
        facing = (normal * forward[..., None, None, :].to(normal.dtype)).sum(-1, keepdim=True)
        normal = torch.where(facing > 0, -normal, normal)
    lights = lights if lights.dim() == 2 else lights[..., None, None, :, :]
    diffuse = torch.relu((normal[..., None, :] * lights).sum(-1)).sum(-1, keepdim=True)
    colour = torch.as_tensor(albedo, dtype=normal.dtype, device=normal.device)
    lit = (colour * (ambient + diffuse)).clamp(0.0, 1.0)
    m = mask[..., None].to(normal.dtype)
    return m * lit + (1.0 - m) * background


def default_renderer(device: torch.device | str | None = None) -> str:
    """The renderer ``auto`` means on ``device``: ``warp`` where it imports and supports the
    device, else ``torch``."""
    from mdcore import registry

    device = torch.device(device if device is not None else "cpu")
    if "warp" in registry.names("renderer"):
        supports = getattr(registry.get("renderer", "warp"), "supports", None)
        if supports is not None and supports(device):
            return "warp"
    return "torch"


def make_renderer(name: str = "auto", device: torch.device | str | None = None) -> Renderer:
    """The registered renderer ``name`` (``auto``: :func:`default_renderer`) for ``device``."""
    from mdcore import registry

    if name == "auto":
        name = default_renderer(device)
    return registry.get("renderer", name)(device=device)
