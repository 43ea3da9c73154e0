"""The distribution installs exactly the five import packages of docs/architecture.md."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "mdcore", "plugins", "cli", "exporters", "models")


def test_wheel_holds_only_the_five_packages_and_the_bundled_model(tmp_path):
    # Build from a copy: setuptools leaves a build/ folder beside the sources it builds.
    source = tmp_path / "src"
    source.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(
                REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__")
            )
        else:
            shutil.copy(REPO / name, source / name)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(source),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path / "wheel"),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "wheel").glob("meshdiffusion-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/", 1)[0] for name in names}
    packages = {t for t in top if not t.endswith(".dist-info")}
    assert packages == {"mdcore", "md_plugins", "md_cli", "md_exporters", "md_models"}
    assert "md_plugins/__init__.py" in names and "md_cli/main.py" in names
    mapped = {
        "mdcore": "mdcore",
        "plugins": "md_plugins",
        "cli": "md_cli",
        "exporters": "md_exporters",
        "models": "md_models",
    }
    for folder, package in mapped.items():
        for init in (REPO / folder).rglob("__init__.py"):
            inside = init.relative_to(REPO / folder).as_posix()
            assert f"{package}/{inside}" in names, f"the wheel lacks {package}/{inside}"
    from md_models import NAME, ONNX_FILES, RUN_FILES

    for name in RUN_FILES + ONNX_FILES:  # the bundled model travels with an install
        assert f"md_models/{NAME}/{name}" in names
    assert "md_models/recipe.sh" not in names
    for name in ("index.html", "gallery.js", "gallery.css", "three/three.min.js", "three/LICENSE"):
        assert f"md_cli/gallery/viewer/{name}" in names  # md view's page works from a wheel
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "md = md_cli.main:main" in text
    assert "[meshdiffusion.builtins]" in text and "md_plugins:BUILTIN_MODULES" in text
