"""The public API of ``mdcore``: explicit, torch-free, and free of plugin imports."""

import ast
import subprocess
import sys
from pathlib import Path

import mdcore
from tests.conftest import modules_after

MDCORE = Path(mdcore.__file__).parent


def test_every_public_name_is_bound():
    for name in mdcore.__all__:
        assert getattr(mdcore, name) is not None, name
    assert mdcore.TetGrid.__module__ == "mdcore.geometry.tetgrid"


def test_unknown_attribute_is_an_attribute_error():
    try:
        mdcore.no_such_thing  # noqa: B018
    except AttributeError as exc:
        assert "no_such_thing" in str(exc)
    else:
        raise AssertionError("expected AttributeError")


#: importable with torch absent: the registry, the data types and the diffusion arithmetic
TORCH_FREE = (
    "mdcore",
    "mdcore.registry",
    "mdcore.errors",
    "mdcore.protocols",
    "mdcore.atomic",
    "mdcore.geometry.tetgrid",
    "mdcore.geometry.mesh",
    "mdcore.geometry.marching_tets_tables",
    "mdcore.render.png",
    "mdcore.diffusion.schedule",
    "mdcore.diffusion.sampler",
    "mdcore.diffusion.loop",
    "mdcore.diffusion.denoiser",
)


def test_import_works_with_torch_blocked():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        f"import importlib\nfor name in {TORCH_FREE!r}:\n    importlib.import_module(name)\n"
        "import mdcore\n"
        "assert mdcore.registry.builtin_modules()\n"
        "print('torch' in sys.modules and sys.modules['torch'] is not None)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_import_does_not_load_the_pipeline_modules():
    assert modules_after("import mdcore", ("torch", "trimesh", "mdcore.fit.fitter")) == []


def _imported_modules(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
    return found


def test_mdcore_imports_no_plugin_and_no_cli_module():
    offending = {
        f"{path.relative_to(MDCORE.parent)}: {module}"
        for path in MDCORE.rglob("*.py")
        for module in _imported_modules(path)
        if module.split(".")[0] in ("md_plugins", "md_cli")
    }
    assert not offending


def test_the_import_scan_sees_imports_inside_functions(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    import md_plugins.grids.bcc\n    from md_cli import main\n")
    assert {"md_plugins.grids.bcc", "md_cli"} <= _imported_modules(probe)
