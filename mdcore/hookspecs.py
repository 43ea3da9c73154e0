"""Hook specifications of the ``meshdiffusion`` pluggy project.

Every hook hands the plugin a typed ``register`` callable (or the click group, for
commands) and returns nothing; the registry records who registered what.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import pluggy

if TYPE_CHECKING:
    import click

PROJECT = "meshdiffusion"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class Register(Protocol):
    """What a ``md_register_*`` hook receives: one component kind's ``register`` callable,
    bound to the plugin that implements the hook, so that what it registers is credited to
    it (``md plugins``, the error for a duplicate name)."""

    #: the component kind this hook registers (``grid``, ``extractor``, ...)
    kind: str
    #: who registers: ``built-in`` or ``distribution==version``
    provider: str

    def __call__(self, name: str, factory: Callable[..., Any], *, description: str = "") -> None:
        """Record ``factory`` as the ``kind`` component ``name`` (kebab-case, unique)."""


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
    (:class:`mdcore.protocols.DenoiserFactory`, :class:`mdcore.protocols.Denoiser`). A network
    that can train on several families takes ``forward(x, t, label=None)``, ``label`` [B] int64
    in [0, config.num_classes] (``num_classes``: no family), when its config's ``num_classes``
    is more than 0.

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
