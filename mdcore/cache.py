"""md's cache folder on disk: built grids, the runtime's execution-provider trials."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$MD_CACHE_DIR``, else ``$XDG_CACHE_HOME/meshdiffusion``, else
    ``~/.cache/meshdiffusion``."""
    if os.environ.get("MD_CACHE_DIR"):
        return Path(os.environ["MD_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "meshdiffusion"
