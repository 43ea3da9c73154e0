"""The exported graph as the OpenVINO provider runs it fastest: GroupNorms as reductions,
nearest upsampling as Resize.

torch.onnx writes a GroupNorm as Reshape [B, G, -1], InstanceNormalization, Reshape back (then
the affine Mul and Add). OpenVINO keeps 3-D volumes channels-blocked, and a reshape that splits
the channels makes it reorder the whole volume to planar and back: on the bundled model those
reorders were 22% of a batch-8 call (OpenVINO 2025.4's profile, 2026-12-25). The same
normalisation written as reductions over the spatial axes (per-channel means averaged over each
group's channels on the small [B, C, 1, 1, 1] tensors) never reshapes the volume. onnxruntime's
own CPU provider is faster with the InstanceNormalization form (one fused kernel), so the file
keeps it and the runtime rewrites its copy for OpenVINO when a session is made.

md export writes nearest upsampling as copies (Unsqueeze, Expand, Reshape per axis), which
onnxruntime's CPU provider runs 3x faster than its Resize; OpenVINO runs those Expands with its
reference kernel (the largest one 5% of a batch-8 call) and Resize with a tuned one.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

#: what a rewritten graph is tagged with in the provider trials' cache (a new rewrite must
#: be tried again before auto trusts it)
REWRITE = "groupnorm-reductions-1 upsample-resize-1"


def group_norms_as_reductions(model: Any) -> int:
    """Rewrite every GroupNorm of ``model`` (an ``onnx.ModelProto``, in place) in the form
    torch.onnx writes it as reductions that keep the volume's shape; returns how many.

    The form: ``Reshape(x, [0, G, -1])`` feeding only an InstanceNormalization of unit scale
    and zero bias, whose output only a ``Reshape(_, Shape(x))`` reads, x of a known rank of 3
    or more; anything else is left as it is. The rewrite computes (x - mean) / sqrt(var + eps)
    with the mean and the variance of each group's channels over the spatial axes, in two
    passes as InstanceNormalization does."""
    from onnx import numpy_helper, shape_inference

    graph = model.graph
    inferred = shape_inference.infer_shapes(model).graph
    ranks = {
        info.name: len(info.type.tensor_type.shape.dim)
        for info in [*inferred.value_info, *inferred.input]
        if info.type.tensor_type.HasField("shape")
    }
    producer, readers, constants = _index(graph)
    added: dict[str, Any] = {}

    def constant(name: str, value: np.ndarray) -> str:
        added.setdefault(name, numpy_helper.from_array(value, name))
        return name

    replaced: dict[int, list[Any]] = {}
    dropped: set[int] = set()
    for norm in graph.node:
        match = _group_norm(norm, producer, readers, constants)
        if match is None or ranks.get(match[0].input[0], 0) < 3:
            continue
        first, last, groups, eps = match
        rank = ranks[first.input[0]]
        names = _Names(
            prefix=f"md_gn{len(replaced)}_",
            spatial=constant(f"md_gn_axes_{rank}", np.arange(2, rank, dtype=np.int64)),
            within=constant("md_gn_axes_group", np.array([2], np.int64)),
            grouped=constant(f"md_gn_groups_{groups}", np.array([0, groups, -1], np.int64)),
            back=constant(f"md_gn_channels_{rank}", np.array([0, -1] + [1] * (rank - 2), np.int64)),
            eps=constant(f"md_gn{len(replaced)}_eps", np.array(eps, np.float32)),
        )
        replaced[id(last)] = _reductions(first.input[0], last.output[0], names)
        dropped |= {id(first), id(norm)}
    if replaced:
        _splice(graph, dropped, replaced, list(added.values()))
    return len(replaced)


class _Names(NamedTuple):
    """The names one rewritten GroupNorm's nodes use: its own prefix and the constants."""

    prefix: str
    spatial: str  # [rank - 2] the axes after the channels
    within: str  # [1] the axis of a group's channels in [B, G, C / G]
    grouped: str  # [3] the shape [B, G, C / G]
    back: str  # [rank] the shape [B, C, 1, ...]
    eps: str  # [] InstanceNormalization's epsilon


def _reductions(x: str, out: str, n: _Names) -> list[Any]:
    """The nodes that normalise ``x`` [B, C, ...] into ``out`` group by group."""
    from onnx import helper

    p = n.prefix

    def group_mean(per_channel: str, tag: str) -> list[Any]:
        """[B, C, 1, ...] per-channel values -> the mean of each one's group, same shape."""
        g, m, s, e = (f"{p}{tag}_{k}" for k in ("g", "m", "s", "e"))
        return [
            helper.make_node("Reshape", [per_channel, n.grouped], [g]),
            helper.make_node("ReduceMean", [g, n.within], [m], keepdims=1),
            helper.make_node("Shape", [g], [s]),
            helper.make_node("Expand", [m, s], [e]),
            helper.make_node("Reshape", [e, n.back], [f"{p}{tag}"]),
        ]

    nodes = [helper.make_node("ReduceMean", [x, n.spatial], [f"{p}channel_mean"], keepdims=1)]
    nodes += group_mean(f"{p}channel_mean", "mean")
    nodes += [
        helper.make_node("Sub", [x, f"{p}mean"], [f"{p}centred"]),
        helper.make_node("Mul", [f"{p}centred", f"{p}centred"], [f"{p}squares"]),
        helper.make_node("ReduceMean", [f"{p}squares", n.spatial], [f"{p}channel_var"], keepdims=1),
    ]
    nodes += group_mean(f"{p}channel_var", "var")
    return nodes + [
        helper.make_node("Add", [f"{p}var", n.eps], [f"{p}var_eps"]),
        helper.make_node("Sqrt", [f"{p}var_eps"], [f"{p}std"]),
        helper.make_node("Div", [f"{p}centred", f"{p}std"], [out]),
    ]


def _group_norm(norm, producer, readers, constants) -> tuple[Any, Any, int, float] | None:
    """(the Reshape before, the Reshape after, G, epsilon) where ``norm`` is an
    InstanceNormalization of torch.onnx's GroupNorm form; None otherwise."""
    if norm.op_type != "InstanceNormalization" or len(norm.input) != 3:
        return None
    first, after = producer.get(norm.input[0]), readers.get(norm.output[0], [])
    if first is None or first.op_type != "Reshape" or [a.op_type for a in after] != ["Reshape"]:
        return None
    shape_of = producer.get(after[0].input[1])
    if shape_of is None or shape_of.op_type != "Shape" or shape_of.input[0] != first.input[0]:
        return None
    scale, bias = constants.get(norm.input[1]), constants.get(norm.input[2])
    if len(readers[first.output[0]]) != 1 or scale is None or bias is None or scale.ndim != 1:
        return None
    if not (scale == 1).all() or not (bias == 0).all():
        return None
    eps = next((a.f for a in norm.attribute if a.name == "epsilon"), 1e-5)
    return first, after[0], int(scale.size), float(eps)


def _index(graph: Any) -> tuple[dict[str, Any], dict[str, list[Any]], dict[str, np.ndarray]]:
    """``graph``'s node writing each value, the nodes reading each value, and its
    initializers as arrays."""
    from onnx import numpy_helper

    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    return producer, readers, constants


def _splice(
    graph: Any, dropped: set[int], replaced: dict[int, list[Any]], initializers: list[Any]
) -> None:
    """``graph`` with the nodes whose ``id`` is a key of ``replaced`` replaced by its nodes,
    those in ``dropped`` removed, then every node and initializer no output needs removed,
    and ``initializers`` added."""
    nodes = []
    for node in graph.node:
        if id(node) in replaced:
            nodes.extend(replaced[id(node)])
        elif id(node) not in dropped:
            nodes.append(node)
    del graph.node[:]
    graph.node.extend(_live(nodes, {out.name for out in graph.output}))
    graph.initializer.extend(initializers)
    _drop_unread(graph)


def _live(nodes: list[Any], outputs: set[str]) -> list[Any]:
    """``nodes`` (in order) that some graph output depends on."""
    needed, kept = set(outputs), []
    for node in reversed(nodes):
        if any(out in needed for out in node.output):
            kept.append(node)
            needed.update(node.input)
    return kept[::-1]


def upsample_copies_as_resize(model: Any) -> int:
    """Rewrite md export's nearest upsampling by copies in ``model`` (in place) as ONNX Resize
    (nearest, asymmetric, floor: output cell i reads input cell i // s); returns how many
    upsamplings (runs of consecutive axes become one Resize).

    The form, per axis a of x [B, C, D, H, W]: ``Unsqueeze(h, [a + 1])``, an Expand by a
    constant block of ones but s at a + 1, read by one Reshape (which merges the two axes);
    anything else is left as it is."""
    from onnx import helper, numpy_helper

    graph = model.graph
    producer, readers, constants = _index(graph)
    copies = {}  # the Reshape's output -> (h, axis of h, factor, the three nodes)
    for expand in graph.node:
        found = _copies(expand, producer, readers, constants)
        if found is not None:
            copies[found[3][2].output[0]] = found
    # a run of copies, each read by the next alone, is one upsampling of several axes
    following = {copy[0]: out for out, copy in copies.items()}  # h -> the copies of h

    def chained(out: str) -> bool:
        return out in following and len(readers[out]) == 1

    added, dropped, replaced = [], set(), {}
    for start, (h, *_) in copies.items():
        if h in copies and chained(h):
            continue  # inside a run that starts earlier
        scales, out = np.ones(5, np.float32), start
        while True:
            _, axis, factor, nodes = copies[out]
            scales[axis] *= factor
            dropped |= {id(node) for node in nodes}
            if not chained(out):
                break
            out = following[out]
        name = f"md_resize{len(replaced)}_scales"
        added.append(numpy_helper.from_array(scales, name))
        replaced[id(copies[out][3][2])] = [
            helper.make_node(
                "Resize",
                [h, "", name],
                [out],
                mode="nearest",
                coordinate_transformation_mode="asymmetric",
                nearest_mode="floor",
            )
        ]
    if replaced:
        _splice(graph, dropped, replaced, added)
    return len(replaced)


def _copies(expand, producer, readers, constants) -> tuple[str, int, int, list[Any]] | None:
    """(h, the axis of h it grows, the factor, [Unsqueeze, Expand, Reshape]) where ``expand``
    is the middle of md export's copies along one axis; None otherwise."""
    if expand.op_type != "Expand":
        return None
    unsqueeze = producer.get(expand.input[0])
    after = readers.get(expand.output[0], [])
    if unsqueeze is None or unsqueeze.op_type != "Unsqueeze" or len(unsqueeze.input) != 2:
        return None
    if [a.op_type for a in after] != ["Reshape"] or len(readers[unsqueeze.output[0]]) != 1:
        return None
    axes, block = constants.get(unsqueeze.input[1]), constants.get(expand.input[1])
    if axes is None or block is None or axes.size != 1 or block.ndim != 1 or block.size != 6:
        return None
    new = int(axes.reshape(-1)[0])
    others = np.delete(block, new)
    if not 3 <= new <= 5 or block[new] < 2 or not (others == 1).all():
        return None
    return unsqueeze.input[0], new - 1, int(block[new]), [unsqueeze, expand, after[0]]


def _drop_unread(graph: Any) -> None:
    """Remove the initializers no node reads."""
    read = {name for node in graph.node for name in node.input}
    kept = [init for init in graph.initializer if init.name in read]
    del graph.initializer[:]
    graph.initializer.extend(kept)
