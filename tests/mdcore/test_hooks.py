"""One test per hook spec: a plugin implementing it is served by the registry.

tests/test_docs.py checks that every hook in mdcore/hookspecs.py has a ``test_<hook>`` here.
"""

from __future__ import annotations

from types import SimpleNamespace

import click
import numpy as np
import torch
from click.testing import CliRunner

from mdcore import Mesh, TetGrid, hookimpl
from mdcore.registry import KIND_HOOKS, Registry


def serve(plugin) -> Registry:
    return Registry(plugins=[("test-plugin", plugin)], builtins=False, entry_points=False)


def one_tet_grid(resolution: int) -> TetGrid:
    verts = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float32) - 0.5
    return TetGrid(
        name="one-tet",
        resolution=resolution,
        verts=verts,
        tets=torch.tensor([[0, 1, 2, 3]]),
        edges=torch.tensor([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]),
        tet_edges=torch.arange(6).reshape(1, 6),
        lattice_index=torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        spacing=1.0,
    )


def test_md_register_grids():
    class Plugin:
        @hookimpl
        def md_register_grids(self, register):
            register("one-tet", one_tet_grid)

    grid = serve(Plugin()).get("grid", "one-tet")(resolution=2)
    assert grid.key == "one-tet-2" and grid.num_tets == 1


def test_md_register_extractors():
    class Centroid:
        def extract(self, grid, sdf, positions):
            no_faces = torch.zeros(0, 3, dtype=torch.int64)
            return [Mesh(p.mean(0, keepdim=True), no_faces) for p in positions]

    class Plugin:
        @hookimpl
        def md_register_extractors(self, register):
            register("centroid", Centroid)

    grid = one_tet_grid(2)
    meshes = (
        serve(Plugin())
        .get("extractor", "centroid")()
        .extract(grid, torch.zeros(1, 4), grid.tensors().verts[None])
    )
    assert torch.allclose(meshes[0].verts, torch.full((1, 3), -0.25))


def test_md_register_renderers():
    class Flat:
        def __init__(self, device=None):
            self.device = device

    class Plugin:
        @hookimpl
        def md_register_renderers(self, register):
            register("flat", Flat, description="renders nothing")

    registry = serve(Plugin())
    assert registry.get("renderer", "flat")(device="cpu").device == "cpu"
    assert registry.entry("renderer", "flat").description == "renders nothing"


def test_md_register_denoisers():
    class Zero(torch.nn.Module):
        def __init__(self, grid, config):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.zeros(()))

        def forward(self, x, t):
            return x * self.scale

    class Plugin:
        @hookimpl
        def md_register_denoisers(self, register):
            register("zero", Zero)

    model = serve(Plugin()).get("denoiser", "zero")(one_tet_grid(2), None)
    x = torch.randn(2, 4, 4)
    assert torch.equal(model(x, torch.tensor([3, 7])), torch.zeros_like(x))


def test_md_register_samplers():
    class Identity:
        def __init__(self, schedule):
            self.timesteps = torch.arange(schedule).flip(0)

        def step(self, model_output, t, x, *, noise=None, generator=None):
            return x - model_output

    class Plugin:
        @hookimpl
        def md_register_samplers(self, register):
            register("identity", Identity)

    sampler = serve(Plugin()).get("sampler", "identity")(5)
    assert sampler.timesteps.tolist() == [4, 3, 2, 1, 0]
    assert sampler.step(torch.ones(1), 4, torch.full((1,), 3.0)).item() == 2.0


def test_md_register_shapes():
    import trimesh

    class Plugin:
        @hookimpl
        def md_register_shapes(self, register):
            register("cube", lambda rng: (trimesh.creation.box([rng.uniform(0.1, 0.9)] * 3), {}))

    mesh, params = serve(Plugin()).get("shape", "cube")(np.random.default_rng(0))
    assert mesh.is_watertight and params == {}


def test_md_register_commands():
    @click.command("hello")
    def hello():
        click.echo("hello from a plugin")

    class Plugin:
        @hookimpl
        def md_register_commands(self, cli):
            cli.add_command(hello)

    group = click.Group("md")
    serve(Plugin()).add_commands(group)
    result = CliRunner().invoke(group, ["hello"])
    assert result.exit_code == 0 and result.output == "hello from a plugin\n"


def test_every_component_hook_receives_a_register_bound_to_its_kind_and_plugin():
    """What :class:`mdcore.hookspecs.Register` promises: ``kind``, ``provider`` and a call
    that adds the factory under that kind, credited to the plugin."""
    received = {}

    def implementation(kind: str):
        @hookimpl(specname=KIND_HOOKS[kind])
        def register_one(register):
            received[kind] = (register.kind, register.provider)
            register(f"one-{kind}", kind.upper, description=f"the {kind}")

        return register_one

    plugin = SimpleNamespace(**{f"register_{kind}": implementation(kind) for kind in KIND_HOOKS})
    registry = serve(plugin)
    for kind in KIND_HOOKS:
        entry = registry.entry(kind, f"one-{kind}")
        assert (entry.factory(), entry.description, entry.provider) == (
            kind.upper(),
            f"the {kind}",
            "test-plugin",
        )
    assert received == {kind: (kind, "test-plugin") for kind in KIND_HOOKS}
