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


def view_corners(screen: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """[K, F, 3, 3] screen corners of every face in every view, from [K, V, 3] and [F, 3]
    (one flat row gather: about twice as fast on the CPU as ``screen[:, faces]``)."""
    views, num_verts = screen.shape[:2]
    base = torch.arange(views, device=faces.device)[:, None, None] * num_verts
    rows = (base + faces).reshape(-1)
    return screen.reshape(-1, 3).index_select(0, rows).reshape(views, -1, 3, 3)


def edge_planes(
    corners: torch.Tensor, origin: tuple[torch.Tensor, torch.Tensor], *, depth: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each triangle's edge and inverse-depth planes about ``origin``, and its signed double area.

    Edge j (joining corners j+1 and j+2) is ``e_j = e_j(origin) + a_j dx + b_j dy``, flipped
    to be >= 0 inside whatever the winding; the inverse depth interpolates 1/z with
    screen-space barycentrics (exact under perspective). The rasterizers evaluate these at
    pixel centres (the warp kernel writes the same expressions in the same order); the
    silhouette walk evaluates the edge planes along pixel segments. A degenerate triangle
    (area 0) gets zero edge planes. Computed and returned one component per row, so that
    every operation runs on contiguous [...] arrays.

    :param corners: [..., 3, 3] screen ``(x, y, depth)`` of the corners.
    :param origin: ``(x, y)``, each [...]: where the planes are written about (the
        rasterizers: the centre of the bounding box's first pixel).
    :param depth: also the inverse-depth plane; without it, 9 rows.
    :returns: ``([12, ...] e0 e1 e2 a0 b0 a1 b1 a2 b2 1/z d/dx d/dy, [...] area)``.
    """
    x, y, z = corners.movedim((-1, -2), (0, 1)).contiguous()  # each [3 (corner), ...]
    xy = torch.stack([x, y])
    o = torch.stack(origin)[:, None]
    u = xy[:, [1, 2, 0]] - o  # corner j+1 of edge j, about origin
    w = xy[:, [2, 0, 1]] - o  # corner j+2
    e = u[0] * w[1] - u[1] * w[0]
    area = e[0] + e[1] + e[2]
    sign = torch.sign(area)  # 0 makes a degenerate triangle's planes vanish
    e = sign * e
    a = sign * (u[1] - w[1])
    b = sign * (w[0] - u[0])
    steps = torch.stack([a, b], dim=1).flatten(0, 1)  # a0 b0 a1 b1 a2 b2
    if not depth:
        return torch.cat([e, steps]), area
    c = torch.stack([e, a, b]) * (1.0 / z)  # [3 (plane), 3 (corner), ...]
    inverse = (c[:, 0] + c[:, 1] + c[:, 2]) * (1.0 / (sign * area))
    return torch.cat([e, steps, inverse]), area


def face_adjacency(faces: torch.Tensor, num_verts: int | None = None) -> torch.Tensor:
    """[F, 3] int64 face across the edge opposite each corner; -1 at boundary or non-manifold.

    Edge j of a face joins its corners j+1 and j+2. Written without host syncs when
    ``num_verts`` (more than the largest vertex index) is given.
    """
    num = faces.shape[0]
    if num == 0:
        return torch.empty(0, 3, dtype=torch.int64, device=faces.device)
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    base = num_verts if num_verts is not None else int(faces.max()) + 1
    sorted_key, order = torch.sort(torch.minimum(a, b) * base + torch.maximum(a, b))
    # half-edges i, i+1 of the sorted list are a 2-face edge when their run has length 2
    joined = torch.nn.functional.pad(sorted_key[1:] == sorted_key[:-1], (1, 1))
    pair = joined[1:-1] & ~joined[:-2] & ~joined[2:]
    first, second = order[:-1], order[1:]
    spare = 3 * num  # unpaired half-edges write into one spare slot, dropped below
    adjacency = torch.full((3 * num + 1,), -1, dtype=torch.int64, device=faces.device)
    adjacency.scatter_(0, torch.where(pair, first, spare), torch.where(pair, second // 3, -1))
    adjacency.scatter_(0, torch.where(pair, second, spare), torch.where(pair, first // 3, -1))
    return adjacency[:-1].reshape(num, 3)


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
    lead = torch.zeros((2, *covered.shape), dtype=torch.bool, device=covered.device)
    for kind, dim in enumerate((-1, -2)):  # horizontal pairs (x, x+1), vertical (y, y+1)
        size = covered.shape[dim]
        lead[kind].narrow(dim, 0, size - 1).copy_(
            covered.narrow(dim, 0, size - 1) != covered.narrow(dim, 1, size - 1)
        )
    kind, first = lead.reshape(2, -1).nonzero().unbind(-1)  # the one host sync here
    if first.numel() == 0:
        return coverage.reshape(tri_id.shape)
    vertical = kind == 1
    second = first + torch.where(vertical, width, 1)
    first_covered = coverage[first] > 0
    inside = torch.where(first_covered, first, second)
    outside = torch.where(first_covered, second, first)
    view = inside // (width * height * layers) % views
    p, q = _pixel_centres(torch.stack([inside, outside]), width, height, screen.dtype)
    num_verts = screen.shape[1]
    with torch.no_grad():
        crossed = _walk_to_silhouette(
            screen.detach(),
            packed.faces,
            face_adjacency(packed.faces, num_verts),
            view,
            tri_id.reshape(-1)[inside],
            p,
            q,
            steps,
            compact=screen.device.type == "cpu",
        )
    edge_verts = packed.faces[:, [1, 2, 2, 0, 0, 1]].reshape(-1, 2)  # half-edge j: j+1 -> j+2
    ends = edge_verts.index_select(0, crossed.clamp_min(0)) + (view * num_verts)[:, None]
    segment = screen.reshape(-1, 3).index_select(0, ends.t().reshape(-1)).reshape(2, -1, 3)
    a, b = segment[0], segment[1]  # [P, 3] each: the crossed edge a -> b
    with torch.no_grad():
        delta = (b - a).abs()
        keep = (crossed >= 0) & ((delta[:, 1] >= delta[:, 0]) != vertical)
    # every pair is computed and the others weighted out: no host sync, and the dropped
    # pairs get a unit denominator so that no inf or NaN reaches the gradients
    e_p, e_q = edge_function(a, b, torch.stack([p, q]))
    alpha = e_p / torch.where(keep, e_p - e_q, 1.0)
    coverage = coverage.index_add(0, inside, torch.where(keep, -torch.relu(0.5 - alpha), 0.0))
    coverage = coverage.index_add(0, outside, torch.where(keep, torch.relu(alpha - 0.5), 0.0))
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
    *,
    compact: bool,
) -> torch.Tensor:
    """Follow segments p -> q across faces to the first silhouette edge.

    Edge planes, orientations and silhouette edges are tabulated once per (view, face), so
    a step is a few gathers and elementwise ops on the segments. ``compact`` drops finished
    segments after each step (fastest on the CPU, where most stop in the first step, at one
    host sync per step); otherwise every step runs on all segments with a mask and no sync,
    which is what a GPU, bound by launches and syncs, wants. Both give the same result.

    :param view, face, p, q: [P], [P], [P, 2], [P, 2]: each segment's view, starting face and
        pixel centres.
    :returns: [P] int64 half-edge ``3 * face + j`` crossed (edge j of that face, opposite its
        corner j), -1 where none was found within ``steps`` faces.
    """
    views = screen.shape[0]
    num_faces = faces.shape[0]
    base = torch.arange(views, device=faces.device)[:, None, None]
    corners = view_corners(screen, faces)
    origins = corners[..., 0, :2].reshape(-1, 2).t().contiguous()  # [2, K*F]
    planes, area = edge_planes(corners, tuple(origins.reshape(2, views, -1)), depth=False)
    planes = planes.reshape(9, -1)
    orientation = torch.sign(area)  # [K, F]
    across = adjacency.clamp_min(0)
    next_row = (base * num_faces + across).reshape(-1)  # the face across, same view
    silhouette = (adjacency < 0).reshape(1, -1) | (
        orientation.reshape(-1).index_select(0, next_row).reshape(views, -1)
        != orientation.repeat_interleave(3, dim=1)
    )
    silhouette = silhouette.reshape(-1)

    ends = torch.stack([p, q]).movedim(-1, 1)  # [2 (p, q), 2 (x, y), P]
    count = face.shape[0]
    row = view * num_faces + face  # (view, face) row of the tables
    crossed = torch.full((count,), -1, dtype=torch.int64, device=face.device)  # in K*F*3
    walking = torch.arange(count, device=face.device)  # compact: the segments still walking
    active = torch.ones(count, dtype=torch.bool, device=face.device)  # masked: the same
    entered = torch.zeros(count, dtype=screen.dtype, device=face.device)
    for _ in range(steps):
        t = planes.index_select(1, row)  # [9, A]
        d = (ends.index_select(2, walking) if compact else ends) - origins.index_select(1, row)
        e = t[None, 0:3] + d[:, 0:1] * t[None, 3:9:2] + d[:, 1:2] * t[None, 4:9:2]  # [2, 3, A]
        fall = e[0] - e[1]  # > 0 for the edges the segment leaves through; e >= 0 inside
        alpha = torch.where(fall > 0, e[0] / fall, torch.inf)
        exit_alpha, exit_edge = torch.maximum(alpha, entered).min(dim=0)
        slot = row * 3 + exit_edge
        crossing = exit_alpha < 1.0  # else the face reaches q: no crossing to find
        at_silhouette = silhouette[slot]
        going = crossing & ~at_silhouette
        if compact:
            crossed[walking] = torch.where(crossing & at_silhouette, slot, -1)
            going = going.nonzero()[:, 0]
            if going.numel() == 0:
                break
            walking, slot, entered = walking[going], slot[going], exit_alpha[going]
        else:
            crossed = torch.where(active & crossing & at_silhouette, slot, crossed)
            active &= going
            entered = exit_alpha
        row = next_row[slot]
    return torch.where(crossed >= 0, crossed - view * (3 * num_faces), -1)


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
