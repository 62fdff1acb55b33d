"""Exact graph rewrites that let ONNX Runtime keep the Monodepth2 decoder in 8-bit.

`quantize_static` leaves the decoder's reflection padding and nearest upsampling in float:
each Pad sits between a DequantizeLinear and a QuantizeLinear with the same parameters, and each
Resize reads the float ELU output. ONNX Runtime does not drop Q/DQ around Pad, and it runs a
Resize between NHWC QLinearConv layers through its generic path (about 1 ns per byte). On the
256x320 ResNet18 model those float copies, Q/DQ pairs and resizes cost about a fifth of the run.
The rewrites, all bit-exact (reflect/edge padding and nearest 2x upsampling only move values,
and quantization is element-wise, so both commute with it):

1. `DQ -> Pad(reflect|edge) -> Q` with equal scale and zero point becomes `Pad` on the 8-bit tensor.
2. `Resize(nearest) -> Q` becomes `Q -> Resize`, so the upsampling moves bytes, not floats.
3. A nearest 2x Resize (asymmetric coordinates, floor rounding, as PyTorch exports it) becomes
   `Transpose(NHWC) -> Reshape -> Expand -> Reshape -> Transpose(NCHW)`. ONNX Runtime's layout
   pass cancels the two transposes against its own, and Expand copies whole channel vectors.

`fold` checks nothing numerically; `python -m edam_training.qdq_fold IN OUT` rewrites a model
file and checks with ONNX Runtime that the outputs are identical on random input.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import onnx
from onnx import helper, numpy_helper, shape_inference


def _attr(node: onnx.NodeProto, name: str, default=None):
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _consumers(graph: onnx.GraphProto, nodes: list[onnx.NodeProto]) -> dict[str, list[int | None]]:
    """Tensor name -> indices into `nodes` of the nodes that read it; None for a graph output,
    a consumer that cannot move."""
    out: dict[str, list[int | None]] = {}
    for i, n in enumerate(nodes):
        for x in n.input:
            out.setdefault(x, []).append(i)
    for o in graph.output:
        out.setdefault(o.name, []).append(None)
    return out


def _same_qparams(graph: onnx.GraphProto, a: onnx.NodeProto, b: onnx.NodeProto) -> bool:
    init = {t.name: t for t in graph.initializer}
    if len(a.input) != len(b.input) or _attr(a, "axis", 1) != _attr(b, "axis", 1):
        return False
    for x, y in zip(a.input[1:], b.input[1:]):
        if x == y:
            continue
        if x not in init or y not in init:
            return False
        ax, ay = numpy_helper.to_array(init[x]), numpy_helper.to_array(init[y])
        if ax.dtype != ay.dtype or not np.array_equal(ax, ay):
            return False
    return True


def _fold_pads(graph: onnx.GraphProto) -> tuple[int, set[int]]:
    """Returns how many Pads now read 8-bit tensors and the indices of the Q/DQ nodes to drop."""
    nodes = list(graph.node)
    prod = {o: i for i, n in enumerate(nodes) for o in n.output}
    cons = _consumers(graph, nodes)
    removed: set[int] = set()
    for n in nodes:
        if n.op_type != "Pad" or _attr(n, "mode", b"constant") not in (b"reflect", b"edge"):
            continue
        i_dq = prod.get(n.input[0])
        after = cons.get(n.output[0], [])
        if i_dq is None or len(after) != 1 or after[0] is None:
            continue
        dq, q = nodes[i_dq], nodes[after[0]]
        if dq.op_type != "DequantizeLinear" or q.op_type != "QuantizeLinear":
            continue
        if len(cons.get(dq.output[0], [])) != 1 or not _same_qparams(graph, dq, q):
            continue
        n.input[0] = dq.input[0]
        n.output[0] = q.output[0]
        if len(n.input) > 2:
            n.input[2] = ""  # a float constant_value would not type-check on 8-bit data; unused here
        removed.update((i_dq, after[0]))
    return len(removed) // 2, removed


def _quantize_before_resize(graph: onnx.GraphProto) -> int:
    nodes = list(graph.node)
    cons = _consumers(graph, nodes)
    count = 0
    for n in nodes:
        if n.op_type != "Resize" or _attr(n, "mode", b"nearest") != b"nearest":
            continue
        after = cons.get(n.output[0], [])
        if len(after) != 1 or after[0] is None or nodes[after[0]].op_type != "QuantizeLinear":
            continue
        q = nodes[after[0]]
        x, y = n.input[0], q.output[0]
        q.input[0] = x
        q.output[0] = x + "_quantized_for_resize"
        n.input[0] = q.output[0]
        n.output[0] = y
        count += 1
    return count


def _expand_nearest_2x(model: onnx.ModelProto) -> int:
    graph = model.graph
    inferred = shape_inference.infer_shapes(model).graph
    shapes = {
        v.name: [d.dim_value if d.HasField("dim_value") else 0 for d in v.type.tensor_type.shape.dim]
        for v in list(inferred.value_info) + list(inferred.input) + list(inferred.output)
    }
    init = {t.name: t for t in graph.initializer}
    new_nodes: list[onnx.NodeProto] = []
    count = 0
    for n in graph.node:
        shape = shapes.get(n.input[0]) if n.op_type == "Resize" else None
        scales = (numpy_helper.to_array(init[n.input[2]]).tolist()
                  if shape and len(n.input) > 2 and n.input[2] in init and len(n.input) < 4 else None)
        if (
            scales != [1.0, 1.0, 2.0, 2.0]
            or len(shape) != 4
            or min(shape) <= 0
            or _attr(n, "mode", b"nearest") != b"nearest"
            or _attr(n, "coordinate_transformation_mode", b"half_pixel") != b"asymmetric"
            or _attr(n, "nearest_mode", b"round_prefer_floor") != b"floor"
        ):
            new_nodes.append(n)
            continue
        count += 1
        b, c, h, w = shape
        p = f"{n.output[0]}_up2"
        for suffix, dims in (("split", [b, h, 1, w, 1, c]), ("tiled", [b, h, 2, w, 2, c]), ("joined", [b, 2 * h, 2 * w, c])):
            graph.initializer.append(numpy_helper.from_array(np.array(dims, np.int64), f"{p}_{suffix}_shape"))
        new_nodes += [
            helper.make_node("Transpose", [n.input[0]], [f"{p}_nhwc"], perm=[0, 2, 3, 1], name=f"{p}_to_nhwc"),
            helper.make_node("Reshape", [f"{p}_nhwc", f"{p}_split_shape"], [f"{p}_split"], name=f"{p}_split"),
            helper.make_node("Expand", [f"{p}_split", f"{p}_tiled_shape"], [f"{p}_tiled"], name=f"{p}_expand"),
            helper.make_node("Reshape", [f"{p}_tiled", f"{p}_joined_shape"], [f"{p}_joined"], name=f"{p}_join"),
            helper.make_node("Transpose", [f"{p}_joined"], [n.output[0]], perm=[0, 3, 1, 2], name=f"{p}_to_nchw"),
        ]
    del graph.node[:]
    graph.node.extend(new_nodes)
    return count


def _topological(graph: onnx.GraphProto, nodes: list[onnx.NodeProto]) -> list[onnx.NodeProto]:
    ready = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    ordered: list[onnx.NodeProto] = []
    pending = nodes
    while pending:
        rest = []
        for n in pending:
            if all(i in ready for i in n.input):
                ordered.append(n)
                ready.update(n.output)
            else:
                rest.append(n)
        if len(rest) == len(pending):
            raise ValueError("graph has a cycle or an undefined input after folding")
        pending = rest
    return ordered


def fold(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """Applies the three rewrites in place and returns the model and how often each applied."""
    graph = model.graph
    pads, removed = _fold_pads(graph)
    kept = [n for i, n in enumerate(graph.node) if i not in removed]
    del graph.node[:]
    graph.node.extend(kept)
    resizes = _quantize_before_resize(graph)
    ordered = _topological(graph, list(graph.node))
    del graph.node[:]
    graph.node.extend(ordered)
    del graph.value_info[:]  # stale after the rewrites; shape inference rebuilds what it needs
    expands = _expand_nearest_2x(model)
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    unused = [t for t in graph.initializer if t.name not in used]  # the Resizes' scales
    for t in unused:
        graph.initializer.remove(t)
    onnx.checker.check_model(model)
    return model, {"pads": pads, "resizes_quantized": resizes, "resizes_as_expand": expands}


def max_output_difference(a: str | bytes, b: str | bytes, seed: int = 0) -> float:
    """Runs two models on the same random input with ONNX Runtime and returns max |a - b|."""
    import onnxruntime as ort

    def session(m):
        return ort.InferenceSession(m, providers=["CPUExecutionProvider"])

    sa, sb = session(a), session(b)
    inp = sa.get_inputs()[0]
    x = np.random.default_rng(seed).random([d if isinstance(d, int) else 1 for d in inp.shape], dtype=np.float32)
    ya = sa.run(None, {inp.name: x})[0]
    yb = sb.run(None, {inp.name: x})[0]
    return float(np.abs(ya.astype(np.float64) - yb.astype(np.float64)).max())


def fold_file(src: str, dst: str) -> dict[str, int]:
    """Folds `src` into `dst` and checks the outputs are bit-identical; raises if not."""
    with open(src, "rb") as f:
        original = f.read()  # kept in memory: dst may be src
    model, counts = fold(onnx.load_from_string(original))
    counts_meta = ",".join(f"{k}={v}" for k, v in counts.items())
    props = {p.key: p for p in model.metadata_props}
    if "qdq_fold" in props:
        props["qdq_fold"].value = counts_meta
    else:
        model.metadata_props.add(key="qdq_fold", value=counts_meta)
    onnx.save(model, dst)
    diff = max_output_difference(original, dst)
    if diff != 0.0:
        raise ValueError(f"{dst}: folded model differs from {src} by {diff:.3e}; expected identical outputs")
    return counts


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="int8 QDQ model from quantize_static")
    ap.add_argument("dst", help="where to write the folded model (may equal src)")
    args = ap.parse_args(argv)
    try:
        counts = fold_file(args.src, args.dst)
    except (ValueError, OSError, onnx.checker.ValidationError) as e:
        sys.exit(f"{args.src}: {e}")
    print(f"{args.dst}: folded {counts}; outputs identical to {args.src}")


if __name__ == "__main__":
    main()
