"""docs/python.md's example runs as written: generate, complete and export from Python."""

from __future__ import annotations

import re

import trimesh

from tests.conftest import REPO

PYTHON_MD = REPO / "docs" / "python.md"


def test_md_from_python_runs_as_written(tmp_path, monkeypatch):
    (code,) = re.findall(r"```python\n(.*?)```", PYTHON_MD.read_text(), flags=re.S)
    assert len([line for line in code.splitlines() if line and "import" not in line]) <= 12
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(PYTHON_MD), "exec"), {"__name__": "docs_python_md"})
    for name in ("chair_0.obj", "chair_1.obj", "completed.obj"):
        mesh = trimesh.load(tmp_path / name, process=False)
        assert len(mesh.faces) > 100 and abs(mesh.vertices).max() <= 0.55, name
    assert (tmp_path / "chairs.onnx").stat().st_size > 1_000_000
    assert '"grid"' in (tmp_path / "chairs.json").read_text()
