"""Fixtures shared by the whole suite."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

# Grids cached on disk by the suite go to a throw-away folder, not the user's cache.
os.environ.setdefault("MD_CACHE_DIR", tempfile.mkdtemp(prefix="md-test-cache-"))

if "PYTEST_XDIST_WORKER" in os.environ:
    # one worker per core (make test): a second OpenMP thread in each would only contend, and
    # waiting threads make the many tiny ops of the training tests many times slower
    os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_PLUGIN = REPO / "docs" / "examples" / "md-plugin-example"


def write_distribution(
    root: Path, name: str, version: str, entry_points: dict[str, str], files: dict[str, str]
) -> Path:
    """An installed-looking distribution under ``root``: a dist-info folder plus its files.

    ``importlib.metadata`` finds it as soon as ``root`` is on ``sys.path``, exactly as it finds a
    pip-installed package, so entry-point discovery is exercised for real.
    """
    dist_info = root / f"{name.replace('-', '_')}-{version}.dist-info"
    dist_info.mkdir(parents=True)
    (dist_info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
    )
    lines = ["[meshdiffusion]"] + [f"{k} = {v}" for k, v in entry_points.items()]
    (dist_info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    for relative, text in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


@pytest.fixture
def site_dir(tmp_path, monkeypatch):
    """A fresh folder on ``sys.path`` to put fake distributions in."""
    root = tmp_path / "site"
    root.mkdir()
    monkeypatch.syspath_prepend(str(root))
    return root


@pytest.fixture
def example_plugin(site_dir):
    """The example plugin of docs/examples, as an installed distribution."""
    source = (EXAMPLE_PLUGIN / "md_plugin_example" / "__init__.py").read_text()
    write_distribution(
        site_dir,
        "md-plugin-example",
        "0.1.0",
        {"vase": "md_plugin_example"},
        {"md_plugin_example/__init__.py": source},
    )
    return site_dir


def run_md(*args: str, env: dict[str, str] | None = None, pythonpath: Path | None = None):
    """Run ``md`` in a subprocess, as a user would; returns the CompletedProcess."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    if pythonpath is not None:
        full_env["PYTHONPATH"] = os.pathsep.join(
            filter(None, [str(pythonpath), full_env.get("PYTHONPATH", "")])
        )
    return subprocess.run(
        [sys.executable, "-m", "md_cli.main", *args],
        capture_output=True,
        text=True,
        env=full_env,
        timeout=300,
    )


def modules_after(statements: str, names: tuple[str, ...]) -> list[str]:
    """Which of the modules ``names`` a fresh interpreter holds after ``statements``."""
    code = f"import sys\n{statements}\nprint(sorted(set({names!r}) & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return ast.literal_eval(out.stdout)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Four synthetic R=8 records (see tests/runs.py)."""
    from tests.runs import synthetic_dataset

    return synthetic_dataset(tmp_path_factory.mktemp("tiny-data"))


@pytest.fixture(scope="session", params=["unet3d", "unet3d-bcc", "gnn"])
def tiny_run(request, tiny_dataset, tmp_path_factory):
    """A trained run of each denoiser's tiny preset on ``tiny_dataset`` (a few steps)."""
    from tests.runs import train_tiny

    run = tmp_path_factory.mktemp(f"tiny-run-{request.param}")
    return train_tiny(tiny_dataset, run, denoiser=request.param)


@pytest.fixture(scope="session")
def tiny_unet_run(tiny_dataset, tmp_path_factory):
    from tests.runs import train_tiny

    return train_tiny(tiny_dataset, tmp_path_factory.mktemp("tiny-unet"), denoiser="unet3d")


@pytest.fixture(scope="session")
def tiny_family_run(tmp_path_factory):
    """A tiny U-Net run of two families, ``ball`` and ``blob`` (see tests/runs.py)."""
    from tests.runs import family_datasets, train_tiny

    folders = family_datasets(tmp_path_factory.mktemp("family-data"))
    return train_tiny(folders, tmp_path_factory.mktemp("family-run"), denoiser="unet3d")
