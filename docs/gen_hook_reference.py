"""Rewrite the generated hook reference in docs/plugins.md from mdcore/hookspecs.py.

Run after changing a hook spec: ``python docs/gen_hook_reference.py``; tests/test_docs.py
fails while docs/plugins.md lacks what this writes.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path

from mdcore import hookspecs

START, END = "<!-- hook-reference:start -->", "<!-- hook-reference:end -->"
PLUGINS_MD = Path(__file__).with_name("plugins.md")


def hook_specs() -> list[Callable[..., None]]:
    """Every hook specification of :mod:`mdcore.hookspecs`, in definition order."""
    marker = f"{hookspecs.PROJECT}_spec"  # the attribute pluggy's HookspecMarker sets
    return [f for f in vars(hookspecs).values() if inspect.isfunction(f) and hasattr(f, marker)]


def signature_text(spec: Callable[..., None]) -> str:
    """``name(arg: Type) -> None`` as written in the spec's source."""
    params = ", ".join(
        f"{p.name}: {p.annotation}" for p in inspect.signature(spec).parameters.values()
    )
    return f"{spec.__name__}({params}) -> None"


def hook_reference() -> str:
    """The hook reference section of docs/plugins.md: each spec's signature and docstring."""
    parts = [f"### `{signature_text(spec)}`\n\n{inspect.getdoc(spec)}\n" for spec in hook_specs()]
    return "\n".join(parts)


def main() -> None:
    text = PLUGINS_MD.read_text()
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    PLUGINS_MD.write_text(f"{head}{START}\n{hook_reference()}{END}{tail}")


if __name__ == "__main__":
    main()
