"""The plugin registry: discovery, a typed ``register`` per component kind, and look-up.

Built-in implementations are registered first, through the same hooks a third-party package
uses: the module list that the entry point of group ``meshdiffusion.builtins`` names (md's own
``md_plugins.BUILTIN_MODULES``; mdcore imports no plugin by name); then entry points of group
``meshdiffusion``. A third-party plugin
that fails to import or to register becomes one warning naming its distribution.
"""

from __future__ import annotations

import importlib
import importlib.metadata as metadata
import os
import re
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import pluggy

from mdcore import hookspecs
from mdcore.errors import MdError

if TYPE_CHECKING:
    import click

ENTRY_POINT_GROUP = "meshdiffusion"
BUILTIN_GROUP = "meshdiffusion.builtins"
BUILTIN = "built-in"

#: component kind -> the hook that registers it
KIND_HOOKS: dict[str, str] = {
    "grid": "md_register_grids",
    "extractor": "md_register_extractors",
    "renderer": "md_register_renderers",
    "denoiser": "md_register_denoisers",
    "sampler": "md_register_samplers",
    "shape": "md_register_shapes",
}
KINDS: tuple[str, ...] = tuple(KIND_HOOKS)

_NAME = re.compile(r"^[a-z0-9]+(-[a-z0-9]+)*$")


class PluginError(MdError):
    """A registration that cannot stand (bad or duplicate name)."""


class UnknownComponentError(MdError, LookupError):
    """No component of that kind has that name."""

    def __str__(self) -> str:
        return str(self.args[0])


class PluginLoadWarning(UserWarning):
    """A third-party plugin failed to import or register and was skipped."""


@dataclass(frozen=True)
class Entry:
    kind: str
    name: str
    factory: Callable[..., Any]
    description: str
    provider: str

    def as_dict(self) -> dict[str, str]:
        return {"name": self.name, "provider": self.provider, "description": self.description}


class Registration:
    """The :class:`mdcore.hookspecs.Register` that the registry hands one plugin's hook for
    ``kind``: each call adds an :class:`Entry` credited to ``provider``."""

    def __init__(self, registry: Registry, kind: str, provider: str) -> None:
        self._registry = registry
        self.kind = kind
        self.provider = provider

    def __call__(self, name: str, factory: Callable[..., Any], *, description: str = "") -> None:
        self._registry._add(Entry(self.kind, name, factory, description, self.provider))


class Deferred:
    """A factory that imports its implementation on the first call, so that registering it
    imports nothing heavy (torch, warp): ``md --help`` and ``md plugins`` stay fast.

    ``Deferred("pkg.module:Name", priority=10)`` calls ``pkg.module.Name`` with the arguments
    it is given. Keyword arguments become attributes: the ones md reads before it builds
    anything (``priority``, ``supports``, ``config_class``) belong here.

    :param target: ``"module:attribute"``, the factory to import.
    """

    def __init__(self, target: str, **attributes: Any) -> None:
        module, sep, name = target.partition(":")
        if not (sep and module and name):
            raise PluginError(f"deferred factory {target!r}: write it as 'module:attribute'")
        self.target = target
        self._module, self._name = module, name
        self.__dict__.update(attributes)

    def load(self) -> Callable[..., Any]:
        """The factory itself, imported.

        :raises PluginError: its module does not import, or lacks the attribute.
        """
        try:
            return getattr(importlib.import_module(self._module), self._name)
        except (ImportError, AttributeError) as exc:
            raise PluginError(
                f"the factory {self.target} cannot be loaded ({type(exc).__name__}: {exc}); "
                "reinstall the plugin that registers it, or block it with MD_DISABLE_PLUGINS"
            ) from None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.load()(*args, **kwargs)

    def __repr__(self) -> str:
        return f"Deferred({self.target!r})"


def builtin_modules() -> list[str]:
    """The built-in plugin modules, in load order, from the ``meshdiffusion.builtins`` entry
    points (each names a sequence of module names)."""
    modules: list[str] = []
    for ep in sorted(metadata.entry_points(group=BUILTIN_GROUP), key=lambda ep: ep.name):
        modules.extend(ep.load())
    if not modules:
        raise PluginError(
            "no built-in plugins found: meshdiffusion is not installed as a package; run "
            "pip install -e . in the repository"
        )
    return modules


def _disabled_from_env() -> frozenset[str]:
    raw = os.environ.get("MD_DISABLE_PLUGINS", "")
    return frozenset(part.strip() for part in raw.split(",") if part.strip())


class Registry:
    """Discovers plugins once, then answers ``get``, ``names`` and ``describe``.

    :param plugins: extra ``(name, object)`` plugins, registered after the built-ins.
    :param builtins: load the built-in modules (entry points of group ``meshdiffusion.builtins``).
    :param entry_points: load entry points of group ``meshdiffusion``.
    :param disabled: names to block; a plugin name (entry point, distribution or built-in
        module) drops the whole plugin, a component name drops that component. Defaults to
        ``MD_DISABLE_PLUGINS`` (comma-separated).
    """

    def __init__(
        self,
        *,
        plugins: Iterable[tuple[str, object]] = (),
        builtins: bool = True,
        entry_points: bool = True,
        disabled: Iterable[str] | None = None,
    ) -> None:
        self._extra = list(plugins)
        self._builtins = builtins
        self._entry_points = entry_points
        self.disabled = frozenset(disabled) if disabled is not None else _disabled_from_env()
        self.pm = pluggy.PluginManager(hookspecs.PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self.warnings: list[str] = []
        self._providers: dict[str, str] = {}
        self._entries: dict[str, dict[str, Entry]] = {kind: {} for kind in KINDS}
        self._loaded = False

    # discovery -------------------------------------------------------------------------

    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        warnings.warn(message, PluginLoadWarning, stacklevel=3)

    def _plug(self, name: str, plugin: object, provider: str) -> None:
        self.pm.register(plugin, name=name)
        self._providers[name] = provider

    def _discover(self) -> None:
        if self._builtins:
            for module_name in builtin_modules():
                if module_name.rsplit(".", 1)[-1] in self.disabled:
                    continue
                self._plug(module_name, importlib.import_module(module_name), BUILTIN)
        for name, plugin in self._extra:
            if name not in self.disabled:
                self._plug(name, plugin, name)
        if self._entry_points:
            for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
                self._load_entry_point(ep)

    def _load_entry_point(self, ep: metadata.EntryPoint) -> None:
        dist = ep.dist
        dist_name = dist.name if dist is not None else "unknown distribution"
        provider = f"{dist_name}=={dist.version}" if dist is not None else dist_name
        if {ep.name, dist_name} & self.disabled:
            return
        try:
            plugin = ep.load()
            self._plug(f"{dist_name}:{ep.name}", plugin, provider)
        except Exception as exc:  # a broken third-party plugin must not break md
            self._warn(
                f"plugin {ep.name!r} from {provider} failed to load and was skipped: "
                f"{type(exc).__name__}: {exc}"
            )

    def _call_hooks(self, hook_name: str, arguments: Callable[[str], dict[str, Any]]) -> None:
        """Call each implementation itself, so that what it registers is credited to it."""
        hook = getattr(self.pm.hook, hook_name)
        for impl in reversed(hook.get_hookimpls()):  # pluggy keeps them last-registered first
            provider = self._providers[impl.plugin_name]
            try:
                given = arguments(provider)
                impl.function(**{name: given[name] for name in impl.argnames})
            except PluginError:
                raise
            except Exception as exc:
                if provider == BUILTIN:
                    raise
                self._warn(
                    f"plugin {impl.plugin_name!r} from {provider} failed in {hook_name} and "
                    f"was skipped: {type(exc).__name__}: {exc}"
                )

    def load(self) -> Registry:
        if self._loaded:
            return self
        self._loaded = True
        self._discover()
        for kind, hook_name in KIND_HOOKS.items():
            self._call_hooks(hook_name, lambda p, k=kind: {"register": Registration(self, k, p)})
        return self

    def _add(self, entry: Entry) -> None:
        if not _NAME.match(entry.name):
            raise PluginError(
                f"{entry.provider} registered {entry.kind} {entry.name!r}: names are "
                "kebab-case (lowercase letters, digits and single dashes)"
            )
        if entry.name in self.disabled:
            return
        known = self._entries[entry.kind]
        if entry.name in known:
            raise PluginError(
                f"duplicate {entry.kind} {entry.name!r}: registered by "
                f"{known[entry.name].provider} and by {entry.provider}"
            )
        known[entry.name] = entry

    # look-up -------------------------------------------------------------------------

    def _check_kind(self, kind: str) -> None:
        if kind not in self._entries:
            raise UnknownComponentError(
                f"unknown component kind {kind!r}; kinds are: {', '.join(KINDS)}"
            )

    def entry(self, kind: str, name: str) -> Entry:
        self.load()
        self._check_kind(kind)
        try:
            return self._entries[kind][name]
        except KeyError:
            known = ", ".join(sorted(self._entries[kind])) or "(none registered)"
            raise UnknownComponentError(f"unknown {kind} {name!r}; known: {known}") from None

    def get(self, kind: str, name: str) -> Callable[..., Any]:
        """The factory registered as ``name`` for ``kind``."""
        return self.entry(kind, name).factory

    def names(self, kind: str) -> list[str]:
        self.load()
        self._check_kind(kind)
        return sorted(self._entries[kind])

    def pick(self, kind: str, name: str, device: Any) -> str:
        """``name``, or for ``"auto"`` the component of ``kind`` to use on ``device``: among
        those whose factory's ``supports(device)`` is true (a factory without it supports
        every device), the one with the highest ``priority`` attribute (default 0), ties
        broken by name. The registry names no component itself. A name that is not
        registered fails here, before the verb starts any work."""
        if name != "auto":
            self.get(kind, name)
            return name
        ranked = []
        for found in self.names(kind):
            factory = self.get(kind, found)
            supports = getattr(factory, "supports", None)
            if supports is None or supports(device):
                ranked.append((-getattr(factory, "priority", 0), found))
        if not ranked:
            raise UnknownComponentError(f"no registered {kind} supports {device}")
        return min(ranked)[1]

    def describe(self) -> dict[str, list[Entry]]:
        """Every kind with its entries, sorted by name."""
        self.load()
        return {
            kind: [e for _, e in sorted(found.items())] for kind, found in self._entries.items()
        }

    def add_commands(self, cli: click.Group) -> None:
        """Let every plugin add its subcommands to ``cli``."""
        self.load()
        self._call_hooks("md_register_commands", lambda _provider: {"cli": cli})


_default: Registry | None = None


def default() -> Registry:
    """The process-wide registry (built-ins plus installed plugins), loaded on first use."""
    global _default
    if _default is None:
        _default = Registry().load()
    return _default


def get(kind: str, name: str) -> Callable[..., Any]:
    """The factory registered as ``name`` for ``kind`` in the default registry."""
    return default().get(kind, name)


def names(kind: str) -> list[str]:
    return default().names(kind)


def pick(kind: str, name: str, device: Any) -> str:
    """:meth:`Registry.pick` on the default registry."""
    return default().pick(kind, name, device)


def describe() -> dict[str, list[Entry]]:
    return default().describe()
