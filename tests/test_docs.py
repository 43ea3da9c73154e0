"""Meta-tests: every hook is documented with its exact signature and has a test of its own."""

from __future__ import annotations

import ast
import importlib.util
import inspect
import sys
from pathlib import Path

import pytest

from mdcore import hookspecs

REPO = Path(__file__).resolve().parents[1]
PLUGINS_MD = (REPO / "docs" / "plugins.md").read_text()


def script(path: str):
    """The repository script at ``path`` (not in any package), imported as a module."""
    spec = importlib.util.spec_from_file_location(Path(path).stem, REPO / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GENERATOR = script("docs/gen_hook_reference.py")
SPECS = GENERATOR.hook_specs()


def test_there_are_hooks():
    assert {s.__name__ for s in SPECS} >= {
        "md_register_grids",
        "md_register_extractors",
        "md_register_renderers",
        "md_register_denoisers",
        "md_register_samplers",
        "md_register_commands",
    }


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.__name__)
def test_hook_documented_with_exact_signature(spec):
    assert f"### `{GENERATOR.signature_text(spec)}`" in PLUGINS_MD


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.__name__)
def test_hook_has_param_lines_for_every_argument(spec):
    doc = inspect.getdoc(spec)
    for name in inspect.signature(spec).parameters:
        assert f":param {name}:" in doc


def test_generated_reference_is_current():
    assert GENERATOR.hook_reference() in PLUGINS_MD, "run: python docs/gen_hook_reference.py"


def test_generated_reference_is_read_from_the_specs_as_they_are(monkeypatch):
    """A spec whose docstring changed makes the reference above out of date."""
    monkeypatch.setattr(hookspecs.md_register_grids, "__doc__", "Register grids, reworded.")
    reference = GENERATOR.hook_reference()
    assert "Register grids, reworded." in reference
    assert reference not in PLUGINS_MD


def test_the_specs_do_not_import_the_registry():
    """mdcore.registry imports the specs; the specs type ``register`` with their own
    protocol, so the two modules form no import circle (not even under TYPE_CHECKING)."""
    tree = ast.parse((REPO / "mdcore" / "hookspecs.py").read_text())
    imported = [
        f"{node.module}.{alias.name}" if isinstance(node, ast.ImportFrom) else alias.name
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in node.names
    ]
    assert "pluggy" in imported  # the walk sees the module's imports
    assert not [name for name in imported if name.startswith("mdcore.registry")]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.__name__)
def test_hook_has_a_test_of_its_own(spec):
    from tests.mdcore import test_hooks

    assert callable(getattr(test_hooks, f"test_{spec.__name__}", None))


COMPONENT_SPECS = [s for s in SPECS if s.__name__ != "md_register_commands"]


@pytest.mark.parametrize("spec", COMPONENT_SPECS, ids=lambda s: s.__name__)
def test_component_hook_points_to_existing_protocols(spec):
    import re

    from mdcore import protocols

    named = re.findall(r":class:`mdcore\.protocols\.(\w+)`", inspect.getdoc(spec))
    assert named, "the hook's docstring names no contract in mdcore.protocols"
    for name in named:
        assert name in protocols.__all__ and hasattr(protocols, name)


def mutation_tool():
    return script("tools/mutation.py")


def test_the_mutation_run_names_only_files_that_exist(monkeypatch):
    """tools/mutation.py lists modules and tests by path; a rename (marching_tets.py became
    the plugin's registration and marching_tets_extractor.py its code) would drop them from
    the run without a word, so the tool refuses to start, and here the list is checked."""
    tool = mutation_tool()
    assert tool.missing_paths() == []
    gone = tool.Group({"md_plugins/extractors/gone.py": ["x_*"]}, ["tests/test_gone.py"])
    monkeypatch.setitem(tool.GROUPS, "gone", gone)
    assert tool.missing_paths() == ["md_plugins/extractors/gone.py", "tests/test_gone.py"]
    assert tool.missing_paths(tool.chosen(["train"])) == []


@pytest.mark.parametrize("timing", [None, "1860\n"], ids=["no run", "seconds alone"])
def test_the_mutation_report_refuses_a_dir_without_a_finished_run(
    tmp_path, monkeypatch, capsys, timing
):
    """`--report-only` on a folder that never finished a run, or on one of a run that wrote
    its seconds without its worker count, says so in one line instead of a traceback."""
    if timing is not None:
        (tmp_path / "seconds").write_text(timing)
    tool = mutation_tool()
    monkeypatch.setattr(sys, "argv", ["mutation.py", "--report-only", "--dir", str(tmp_path)])
    assert tool.main() == 2
    assert capsys.readouterr().err == (
        f"{tmp_path} holds no finished run of this tool; run it without --report-only\n"
    )
    assert not (tmp_path / "report.md").exists()
