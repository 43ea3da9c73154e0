"""The ``openvino-native`` provider: OpenVINO's own runtime (``pip install openvino``, beside
onnxruntime) behind the one method of an onnxruntime session the runtime calls.

It compiles the graph once per batch size with every shape static: OpenVINO's CPU plugin then
picks its kernels for the actual sizes, which a graph of a dynamic batch leaves it to guess
(the bundled model at batch 8: 242.9 ms static against 284.0 dynamic, one sitting,
2026-12-25). A compile takes about half a second, and a sampling run calls one batch size;
OpenVINO keeps what it compiled in ``<cache>/openvino`` (md's cache folder), so a later
process reads it back instead.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np

from md_exporters.model_json import ModelFileError
from mdcore.cache import cache_dir
from mdcore.errors import one_line


class OpenVinoSession:
    """``run(["eps"], feeds) -> [eps]`` on OpenVINO's CPU plugin in float32.

    :param graph: the ONNX graph, a file path or its bytes.
    :param path: the model file, for errors.
    :param threads: CPU threads (None: OpenVINO's default, all cores)."""

    def __init__(self, graph: str | bytes, path: Path, threads: int | None) -> None:
        import openvino as ov

        self.core = ov.Core()
        cache = cache_dir() / "openvino"
        with contextlib.suppress(OSError):  # no cache folder: each process compiles anew
            cache.mkdir(parents=True, exist_ok=True)
            self.core.set_property({"CACHE_DIR": str(cache)})
        self.path = path
        self.config: dict[str, Any] = {
            # OpenVINO would compute in bf16 where the CPU has it (this project's does)
            "INFERENCE_PRECISION_HINT": "f32",
            "PERFORMANCE_HINT": "LATENCY",
        }
        if threads is not None:
            self.config["INFERENCE_NUM_THREADS"] = threads
        try:
            if isinstance(graph, bytes):
                self.model = self.core.read_model(graph, b"")
            else:
                self.model = self.core.read_model(graph)
        except RuntimeError as exc:
            raise ModelFileError(
                f"{path}: OpenVINO cannot read it ({one_line(exc)}); re-export it with md export"
            ) from None
        self.requests: dict[tuple[tuple[int, ...], ...], Any] = {}

    def run(self, names: list[str] | None, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The outputs ``names`` (None: all) for ``feeds``, compiled for their shapes on first
        use; each a copy (OpenVINO reuses its output buffers)."""
        shapes = tuple(tuple(feeds[name].shape) for name in sorted(feeds))
        request = self.requests.get(shapes)
        try:
            if request is None:
                request = self.requests[shapes] = self._compile(feeds)
            results = request.infer(feeds)
        except RuntimeError as exc:
            raise ModelFileError(
                f"{self.path}: OpenVINO cannot run it on x {list(feeds['x'].shape)} "
                f"({one_line(exc)}); export the run again with md export"
            ) from None
        by_name = {port.get_any_name(): value for port, value in results.items()}
        return [np.array(by_name[name]) for name in (names or list(by_name))]

    def _compile(self, feeds: dict[str, np.ndarray]) -> Any:
        model = self.model.clone()
        model.reshape({name: list(value.shape) for name, value in feeds.items()})
        return self.core.compile_model(model, "CPU", self.config).create_infer_request()
