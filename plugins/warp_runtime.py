"""Import and start NVIDIA Warp once for the Warp plugins, keeping its start-up chatter off
md's output."""

from __future__ import annotations

import functools
import os
import sys
import tempfile

from mdcore.errors import MdError

#: printed by warp's native library on every machine without a GPU; CPU kernels still run
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


@functools.cache
def import_warp(feature: str):
    """The initialised ``warp`` module; ``feature`` names who needs it in the error.

    :raises MdError: warp-lang is not installed.
    """
    try:
        import warp as wp
    except ImportError as exc:
        raise MdError(
            f"{feature} needs warp-lang ({exc}); pip install warp-lang, or pick the torch backend"
        ) from None
    # the greeting and per-module build lines go to stdout, in the middle of command output
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    with _without_driver_notice():
        wp.init()
    return wp


def warp_supports(device) -> bool:
    """Whether warp imports and can launch kernels on ``device`` (a torch device or its name,
    read by name so that asking needs no torch)."""
    try:
        wp = import_warp("warp")
    except Exception:  # warp missing or broken: the torch components serve instead
        return False
    kind = str(device).partition(":")[0]
    if kind == "cpu":
        return True
    return kind == "cuda" and wp.is_cuda_available()


class _without_driver_notice:
    """Drop warp's no-driver notice, written by C code straight to file descriptor 2 (so
    ``sys.stderr`` redirection cannot catch it); every other line it writes is passed on."""

    def __enter__(self) -> None:
        sys.stderr.flush()
        self._saved = os.dup(2)
        self._capture = tempfile.TemporaryFile()
        os.dup2(self._capture.fileno(), 2)

    def __exit__(self, *exc) -> None:
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._capture.seek(0)
        text = self._capture.read().decode(errors="replace")
        self._capture.close()
        rest = [line for line in text.splitlines(keepends=True) if _NO_DRIVER not in line]
        sys.stderr.write("".join(rest))
