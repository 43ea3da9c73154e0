"""mdcore takes components as objects: it reaches the plugin registry only through
mdcore.components (``named`` for a component a file names; ``chosen`` from the documented edge
constructors alone), and names no plugin in its code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from mdcore import components, registry
from mdcore.errors import MdError
from tests.conftest import REPO

CORE = REPO / "mdcore"
#: the registry itself, the package's re-exports of it, and the one module that looks up
REGISTRY_MODULES = {"registry.py", "__init__.py", "components.py"}
#: what ``from mdcore import ...`` may not take outside them: the registry and its look-ups
REGISTRY_NAMES = {"registry", "Registry", "get", "pick", "names", "describe"}
#: functions that resolve a caller's choice (a name or ``auto``) of a component
EDGE_CONSTRUCTORS = {"from_run"}


def core_modules() -> list[Path]:
    return sorted(path for path in CORE.rglob("*.py") if "__pycache__" not in path.parts)


def registry_uses(tree: ast.Module) -> list[tuple[int, str]]:
    """Where a module imports the registry or reaches it as an attribute of ``mdcore``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name == "mdcore.registry"]
        elif isinstance(node, ast.ImportFrom) and node.module == "mdcore.registry":
            found.append((node.lineno, "from mdcore.registry import ..."))
        elif isinstance(node, ast.ImportFrom) and node.module == "mdcore":
            found += [(node.lineno, a.name) for a in node.names if a.name in REGISTRY_NAMES]
        elif (
            isinstance(node, ast.Attribute)
            and node.attr in REGISTRY_NAMES
            and isinstance(node.value, ast.Name)
            and node.value.id == "mdcore"
        ):
            found.append((node.lineno, f"mdcore.{node.attr}"))
    return found


def test_core_reaches_the_registry_only_through_components():
    offenders = {
        str(path.relative_to(REPO)): uses
        for path in core_modules()
        if path.relative_to(CORE).as_posix() not in REGISTRY_MODULES
        and (uses := registry_uses(ast.parse(path.read_text())))
    }
    assert offenders == {}


def test_the_registry_check_catches_each_way_in():
    for source in [
        "from mdcore import registry",
        "from mdcore import get as lookup",
        "import mdcore.registry",
        "from mdcore.registry import Deferred",
        "import mdcore\nmdcore.pick('sampler', 'auto', None)",
    ]:
        assert registry_uses(ast.parse(source)), source
    assert not registry_uses(ast.parse("from mdcore import components, MdError"))


def chosen_callers(tree: ast.Module) -> list[tuple[int, str]]:
    """(line, enclosing function) of every call of ``components.chosen``."""
    calls = []

    def visit(node: ast.AST, function: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else None
            if isinstance(child, ast.Call):
                target = child.func
                called = target.attr if isinstance(target, ast.Attribute) else None
                called = target.id if isinstance(target, ast.Name) else called
                if called == "chosen":
                    calls.append((child.lineno, function))
            visit(child, name or function)

    visit(tree, "<module>")
    return calls


def test_only_the_edge_constructors_resolve_a_callers_choice():
    callers = {
        (str(path.relative_to(REPO)), function)
        for path in core_modules()
        if path.name != "components.py"
        for _, function in chosen_callers(ast.parse(path.read_text()))
    }
    assert callers, "from_run resolves its sampler and extractor through components.chosen"
    assert {function for _, function in callers} <= EDGE_CONSTRUCTORS, callers
    assert chosen_callers(ast.parse("def deep():\n    components.chosen('a', 'b', 0)")) == [
        (2, "deep")
    ]


def string_constants(tree: ast.Module) -> list[ast.Constant]:
    """The module's string constants that are not docstrings."""
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docstrings
    ]


#: (module, string) pairs that name something else than a plugin: arrays.py tells torch
#: tensors by the name of the package that made them
NOT_PLUGIN_NAMES = {("mdcore/diffusion/arrays.py", "torch")}


def test_core_code_names_no_plugin():
    plugins = {entry.name for entries in registry.describe().values() for entry in entries}
    assert {"ddim", "bcc", "marching-tets", "unet3d"} <= plugins
    named = {
        (path.relative_to(REPO).as_posix(), node.value, node.lineno)
        for path in core_modules()
        for node in string_constants(ast.parse(path.read_text()))
        if node.value in plugins
    }
    assert {(module, value) for module, value, _ in named} == NOT_PLUGIN_NAMES, named


def test_a_component_a_file_names_that_no_plugin_provides_names_the_file():
    assert components.named("grid", "bcc", where="r.safetensors") is registry.get("grid", "bcc")
    with pytest.raises(MdError, match=r"^r.safetensors names grid 'hexa', which no installed"):
        components.named("grid", "hexa", where="r.safetensors")
