"""The graph OpenVINO is given: every GroupNorm of torch.onnx's form rewritten as reductions
that compute the same normalisation, and nothing else touched."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from md_exporters.openvino_graph import group_norms_as_reductions, upsample_copies_as_resize
from md_exporters.runtime import session_graph
from md_models import bundled_onnx


def run(model_or_path, feeds):
    source = model_or_path if isinstance(model_or_path, str) else model_or_path.SerializeToString()
    session = ort.InferenceSession(source, providers=["CPUExecutionProvider"])
    return session.run(None, feeds)[0]


def group_norm_graph(shape, groups, scale=1.0, eps=1e-5):
    """torch.onnx's GroupNorm form on x of ``shape`` (dynamic batch): Reshape [0, G, -1],
    InstanceNormalization (scale ``scale``, bias 0), Reshape to Shape(x)."""
    c = shape[1]
    nodes = [
        helper.make_node("Reshape", ["x", "grouped"], ["g"]),
        helper.make_node("InstanceNormalization", ["g", "scale", "bias"], ["n"], epsilon=eps),
        helper.make_node("Shape", ["x"], ["shape"]),
        helper.make_node("Reshape", ["n", "shape"], ["y"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([0, groups, -1], np.int64), "grouped"),
        numpy_helper.from_array(np.full(groups, scale, np.float32), "scale"),
        numpy_helper.from_array(np.zeros(groups, np.float32), "bias"),
    ]
    dims = ["B", c, *shape[2:]]
    graph = helper.make_graph(
        nodes,
        "group_norm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, dims)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, dims)],
        inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def reference_group_norm(x, groups, eps=1e-5):
    """float64 GroupNorm without affine terms: each group's channels and positions share one
    mean and variance."""
    b, c = x.shape[:2]
    g = x.astype(np.float64).reshape(b, groups, -1)
    out = (g - g.mean(2, keepdims=True)) / np.sqrt(g.var(2, keepdims=True) + eps)
    return out.reshape(x.shape)


@pytest.mark.parametrize("shape", [(2, 8, 5, 6, 7), (3, 6, 11)], ids=["volume", "vertices"])
@pytest.mark.parametrize("groups", [1, 2, 6])
def test_a_rewritten_group_norm_computes_the_same_normalisation(shape, groups):
    if shape[1] % groups:
        pytest.skip("groups must divide the channels")
    model = group_norm_graph(shape, groups)
    x = np.random.default_rng(groups).normal(3.0, 2.0, shape).astype(np.float32)
    before = run(model, {"x": x})
    assert group_norms_as_reductions(model) == 1
    assert "InstanceNormalization" not in {node.op_type for node in model.graph.node}
    onnx.checker.check_model(model)
    after = run(model, {"x": x})
    np.testing.assert_allclose(before, reference_group_norm(x, groups), atol=1e-5)
    np.testing.assert_allclose(after, reference_group_norm(x, groups), atol=1e-5)
    # its batch stays dynamic: one row alone gives that row's result
    np.testing.assert_allclose(run(model, {"x": x[1:2]}), after[1:2], atol=1e-6)


def test_an_instance_normalization_of_another_form_is_left_alone():
    model = group_norm_graph((2, 4, 3, 3, 3), 2, scale=2.0)  # a learnt scale: not torch's form
    before = model.SerializeToString()
    assert group_norms_as_reductions(model) == 0
    assert model.SerializeToString() == before


def test_the_bundled_model_rewritten_gives_the_same_eps():
    model = onnx.load(str(bundled_onnx()))
    count = sum(node.op_type == "InstanceNormalization" for node in model.graph.node)
    copies = sum(node.op_type == "Expand" for node in model.graph.node) - 1  # one is the mask's
    assert group_norms_as_reductions(model) == count == 46
    assert upsample_copies_as_resize(model) >= 3  # the decoder's three upsamplings
    ops = [node.op_type for node in model.graph.node]
    assert ops.count("Expand") == 1 + 2 * count  # the mask's and the rewrite's own
    assert copies == 9 and "Resize" in ops
    onnx.checker.check_model(model)
    assert not {"InstanceNormalization"} & {node.op_type for node in model.graph.node}
    read = {name for node in model.graph.node for name in node.input}
    assert all(init.name in read for init in model.graph.initializer)  # no dead weights
    assert group_norms_as_reductions(model) == upsample_copies_as_resize(model) == 0
    rng = np.random.default_rng(0)
    num_verts = model.graph.input[0].type.tensor_type.shape.dim[1].dim_value
    feeds = {
        "x": rng.standard_normal((3, num_verts, 4)).astype(np.float32),
        "t": np.array([0, 500, 999], np.int64),
    }
    expected = run(str(bundled_onnx()), feeds)
    got = run(model, feeds)
    assert np.abs(got - expected).max() <= 1e-5 * np.abs(expected).max()


def test_openvino_sessions_are_made_from_the_rewritten_graph_and_others_from_the_file():
    path = bundled_onnx()
    assert session_graph(path, "cpu") == str(path)
    graph = onnx.load_from_string(session_graph(path, "openvino"))
    ops = {node.op_type for node in graph.graph.node}
    assert "InstanceNormalization" not in ops and "ReduceMean" in ops


def copies_graph(shape, factor):
    """md export's nearest upsampling of x ``shape`` [B, C, D, H, W] by ``factor``, one axis
    at a time: Unsqueeze, Expand by a block, Reshape to the grown shape."""
    nodes, inits, h, dims = [], [], "x", list(shape)
    for i, axis in enumerate((2, 3, 4)):
        block = [1] * 6
        block[axis + 1] = factor
        dims[axis] *= factor
        inits += [
            numpy_helper.from_array(np.array([axis + 1], np.int64), f"axes{i}"),
            numpy_helper.from_array(np.array(block, np.int64), f"block{i}"),
            numpy_helper.from_array(np.array([0, *dims[1:]], np.int64), f"grown{i}"),
        ]
        nodes += [
            helper.make_node("Unsqueeze", [h, f"axes{i}"], [f"u{i}"]),
            helper.make_node("Expand", [f"u{i}", f"block{i}"], [f"e{i}"]),
            helper.make_node("Reshape", [f"e{i}", f"grown{i}"], [f"h{i}"]),
        ]
        h = f"h{i}"
    graph = helper.make_graph(
        nodes,
        "copies",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", *shape[1:]])],
        [helper.make_tensor_value_info(h, TensorProto.FLOAT, ["B", *dims[1:]])],
        inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


@pytest.mark.parametrize("factor", [2, 3])
def test_upsampling_copies_become_one_resize_of_the_same_cells(factor):
    shape = (2, 3, 2, 3, 4)
    model = copies_graph(shape, factor)
    x = np.random.default_rng(factor).standard_normal(shape).astype(np.float32)
    expected = x.repeat(factor, 2).repeat(factor, 3).repeat(factor, 4)
    np.testing.assert_array_equal(run(model, {"x": x}), expected)
    assert upsample_copies_as_resize(model) == 1
    assert [node.op_type for node in model.graph.node] == ["Resize"]
    onnx.checker.check_model(model)
    np.testing.assert_array_equal(run(model, {"x": x}), expected)
