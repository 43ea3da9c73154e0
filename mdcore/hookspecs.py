"""Hook specifications of the ``meshdiffusion`` pluggy project.

Every hook hands the plugin a typed ``register`` callable (or the click group, for
commands) and returns nothing; the registry records who registered what.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    import click

    from mdcore.registry import Register

PROJECT = "meshdiffusion"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def md_register_grids(register: Register) -> None:
    """Register tetrahedral grid factories.

    A grid factory is called as ``factory(resolution: int) -> TetGrid``
    (:class:`mdcore.protocols.GridFactory`).

    :param register: call ``register(name, factory, *, description="")`` once per grid.
    """


@hookspec
def md_register_extractors(register: Register) -> None:
    """Register surface extractors.

    A factory is called with no arguments and returns an object with
    ``extract(grid, sdf [B,V], positions [B,V,3]) -> list[Mesh]``
    (:class:`mdcore.protocols.ExtractorFactory`, :class:`mdcore.protocols.Extractor`).

    :param register: call ``register(name, factory, *, description="")`` once per extractor.
    """


@hookspec
def md_register_renderers(register: Register) -> None:
    """Register differentiable rasterizers.

    A factory is called as ``factory(device=None)`` and returns an object with
    ``render(meshes, cameras, size, layers=2) -> RenderOutput``
    (:class:`mdcore.protocols.RendererFactory`, :class:`mdcore.protocols.Renderer`).

    :param register: call ``register(name, factory, *, description="")`` once per renderer.
    """


@hookspec
def md_register_denoisers(register: Register) -> None:
    """Register denoiser networks.

    A factory is called as ``factory(grid, config)`` and returns an ``nn.Module`` with
    ``forward(x [B,V,4], t [B]) -> eps [B,V,4]``; it carries ``config_class``, the
    :class:`mdcore.diffusion.denoiser.DenoiserConfig` with its presets
    (:class:`mdcore.protocols.DenoiserFactory`, :class:`mdcore.protocols.Denoiser`).

    :param register: call ``register(name, factory, *, description="")`` once per denoiser.
    """


@hookspec
def md_register_samplers(register: Register) -> None:
    """Register reverse-process samplers.

    A factory is called as ``factory(schedule, **options)`` and returns an object with
    ``set_timesteps(n)``, ``timesteps`` and ``step(model_output, t, x, *, noise=None,
    generator=None) -> x_prev`` (:class:`mdcore.protocols.SamplerFactory`,
    :class:`mdcore.protocols.Sampler`).

    :param register: call ``register(name, factory, *, description="")`` once per sampler.
    """


@hookspec
def md_register_shapes(register: Register) -> None:
    """Register procedural shape families for ``md shapes``.

    A factory is called as ``factory(rng: numpy.random.Generator) -> (trimesh.Trimesh, dict)``
    and returns one mesh with the parameters that made it
    (:class:`mdcore.protocols.ShapeFamily`).

    :param register: call ``register(name, factory, *, description="")`` once per family.
    """


@hookspec
def md_register_commands(cli: click.Group) -> None:
    """Add subcommands to the ``md`` command line.

    :param cli: the ``md`` click group; call ``cli.add_command(command)``.
    """


def hook_specs() -> list:
    """Every hook specification function, in definition order."""
    return [f for name, f in globals().items() if name.startswith("md_register_")]


def signature_text(spec) -> str:
    """``name(arg: Type) -> None`` as written in the spec's source."""
    import inspect

    params = ", ".join(
        f"{p.name}: {p.annotation}" for p in inspect.signature(spec).parameters.values()
    )
    return f"{spec.__name__}({params}) -> None"


def hook_reference() -> str:
    """The hook reference section of docs/plugins.md, generated from the specs above."""
    import inspect

    parts = []
    for spec in hook_specs():
        parts.append(f"### `{signature_text(spec)}`\n\n{inspect.getdoc(spec)}\n")
    return "\n".join(parts)
