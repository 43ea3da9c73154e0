"""The ``openvino-native`` provider: OpenVINO's own runtime behind the runtime's session call,
compiled per batch size, computing what onnxruntime's CPU provider computes."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from md_exporters.model_json import ModelFileError
from md_exporters.providers import ProviderError, check_provider
from md_exporters.runtime import OnnxModel
from md_models import bundled_onnx

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None


@pytest.mark.skipif(HAS_OPENVINO, reason="openvino is installed here")
def test_without_openvino_the_provider_says_how_to_install_it():
    with pytest.raises(ProviderError, match=r"openvino-native provider is not installed: pip in"):
        check_provider("openvino-native")


@pytest.mark.skipif(not HAS_OPENVINO, reason="needs openvino (pip install openvino)")
def test_it_computes_the_cpu_providers_eps_at_each_batch_size_it_is_given():
    native = OnnxModel.load(bundled_onnx(), threads=2, provider="openvino-native")
    cpu = OnnxModel.load(bundled_onnx(), threads=2, provider="cpu")
    rng = np.random.default_rng(0)
    first = None
    for batch in (1, 3, 1):
        x = rng.standard_normal((batch, native.grid.num_verts, 4)).astype(np.float32)
        t = rng.integers(0, 1000, batch)
        got, expected = native(x, t), cpu(x, t)
        assert got.shape == expected.shape and got.dtype == np.float32
        assert np.abs(got - expected).max() <= 1e-4 * np.abs(expected).max()
        if first is None:
            first, kept = got, got.copy()
    np.testing.assert_array_equal(first, kept)  # a later call did not write over it
    assert len(native.session.requests) == 2  # compiled once per batch size


@pytest.mark.skipif(not HAS_OPENVINO, reason="needs openvino (pip install openvino)")
def test_what_openvino_cannot_run_is_one_line_naming_the_file():
    native = OnnxModel.load(bundled_onnx(), threads=2, provider="openvino-native")
    x = np.zeros((1, native.grid.num_verts + 1, 4), np.float32)  # past the runtime's checks
    with pytest.raises(ModelFileError, match=r"model.onnx: OpenVINO cannot run it on x \[1, "):
        native.session.run(["eps"], {"x": x, "t": np.zeros(1, np.int64)})
