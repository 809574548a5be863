"""Passes over ONNX graphs that jax2onnx writes, the edge of :mod:`gatejax.detectors.gatenet.onnx_export`.

Each pass rewrites a traced graph in place into the documented opset-13 form that onnxruntime
and the graph checks accept (shape arithmetic that does not depend on the batch folded, Slice
ends and Reshape targets made constant, explicit pads, opset-15 ``Shape`` slices and boolean
``Where`` rewritten for opset 13, empty Concat inputs dropped, Loop results shaped) and returns
how many nodes it changed; :func:`_infer_value_info` regenerates the value_info by strict ONNX
shape inference. ``onnx_export.trace`` runs them in order; on unfiltered GateNet and baseline
graphs every pass changes nothing.
"""

from __future__ import annotations

import numpy as np

from gatejax.detectors.gatenet.export import ExportError


def value_dims(value_info) -> list[int | str] | None:
    """Dimensions of a value_info: ints and the names of symbolic ones (``"?"`` if unnamed);
    ``None`` when it has no shape."""
    t = value_info.type.tensor_type
    if not t.HasField("shape"):
        return None
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in t.shape.dim]


FOLD_LIMIT = 4096  # elements: shape arithmetic and index vectors are folded, image-sized tensors are not


def _fold_constants(m) -> int:
    """Evaluate the shape and index arithmetic once, at export, in the graph and its ``Loop``
    bodies: a ``Shape`` whose dimensions (the converter's annotation) are static, a ``Gather``
    of a ``Shape``'s static entries, then every node whose inputs are all constants and whose
    output has at most :data:`FOLD_LIMIT` elements (``onnx.reference``), each replaced by an
    initializer.

    With a symbolic batch jax2onnx computes index ranges (``lax.rev``'s, for the filters'
    reflected borders) and slice limits from the input's shape at run time, and inside a loop
    body it builds ``GatherND`` indices from ranges; both hide static shapes from shape
    inference. Whatever depends on the batch or on the images stays.
    """
    from onnx import AttributeProto, helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    opsets = {o.domain: o.version for o in m.opset_import}
    changed = 0

    def fold(graph, outer: dict[str, np.ndarray]) -> None:
        nonlocal changed
        shapes = {vi.name: value_dims(vi) for vi in [*graph.input, *graph.value_info, *graph.output]}
        consts = {**outer, **{i.name: numpy_helper.to_array(i) for i in graph.initializer}}
        for vi in graph.input:  # a subgraph's inputs shadow the outer scope
            consts.pop(vi.name, None)
        producer = {o: n for n in graph.node for o in n.output}
        outputs = {o.name for o in graph.output}

        def shape_entries(node):
            dims = shapes.get(node.input[0])
            if dims is None:
                return None
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            return dims[attrs.get("start", 0): attrs.get("end", len(dims))]

        def value_of(node):
            if node.op_type == "Shape":
                dims = shape_entries(node)
                static = dims is not None and all(isinstance(d, int) for d in dims)
                return np.array(dims, np.int64) if static else None
            if (node.op_type == "Gather" and node.input[1] in consts and node.input[0] in producer
                    and producer[node.input[0]].op_type == "Shape"):
                dims = shape_entries(producer[node.input[0]])
                if dims is None:
                    return None
                picked = np.take(np.array(dims, object), consts[node.input[1]])
                return picked.astype(np.int64) if all(isinstance(d, int) for d in np.ravel(picked)) else None
            inputs = [i for i in node.input if i]
            if (not inputs or len(node.output) != 1 or any(i not in consts for i in inputs)
                    or any(a.type in (AttributeProto.GRAPH, AttributeProto.GRAPHS) for a in node.attribute)
                    or any(consts[i].size > FOLD_LIMIT for i in inputs)):
                return None
            return ReferenceEvaluator(node, opsets=opsets).run(None, {i: consts[i] for i in inputs})[0]

        progress = True
        while progress:
            progress = False
            for node in list(graph.node):
                if node.output[0] in outputs:
                    continue
                value = value_of(node)
                if value is None or np.size(value) > FOLD_LIMIT:
                    continue
                graph.node.remove(node)
                consts[node.output[0]] = np.asarray(value)
                graph.initializer.append(numpy_helper.from_array(consts[node.output[0]], node.output[0]))
                changed += 1
                progress = True
        for node in graph.node:
            for a in node.attribute:
                if a.type == AttributeProto.GRAPH:
                    fold(a.g, consts)

    fold(m.graph, {})
    return changed


def _constant_reshapes(m) -> int:
    """Replace run-time-computed Reshape targets by constants (``0``: copy the batch).

    The target comes from the converter's annotation of the Reshape's output (all static, or
    the batch as its one symbol: a slice of the batch's first image, as ``jnp.pad``'s edge mode
    takes one, has none); a wrong one
    cannot survive: strict shape inference, the fixed output shape and the numerical
    comparison with JAX all check it.
    """
    from onnx import numpy_helper

    known = {i.name for i in m.graph.initializer}
    shapes = {vi.name: value_dims(vi) for vi in [*m.graph.input, *m.graph.value_info, *m.graph.output]}
    changed = 0
    for node in m.graph.node:
        if node.op_type != "Reshape" or node.input[1] in known:
            continue
        dims = shapes.get(node.output[0])
        if dims is None or sum(isinstance(d, str) for d in dims) > 1:
            raise ExportError(f"Reshape {node.name}: cannot make its target constant from shape {dims}")
        # 0 copies the input's dimension (so shape inference keeps the symbol), -1 infers it.
        src = shapes.get(node.input[0]) or []
        target = np.array([
            (0 if j < len(src) and src[j] == d else -1) if isinstance(d, str) else d
            for j, d in enumerate(dims)
        ], np.int64)
        name = f"{node.name or node.output[0]}_target"
        m.graph.initializer.append(numpy_helper.from_array(target, name))
        node.input[1] = name
        known.add(name)
        changed += 1
    return changed


def _constant_slice_ends(m) -> int:
    """Replace run-time-computed ``Slice`` ends by constants, as :func:`_constant_reshapes` does
    for Reshape targets: with a symbolic batch jax2onnx reads a slice's limit on the batch axis
    from the input's shape, and shape inference then loses every dimension of the result. A
    static output dimension gives ``start + dim * step``; the batch, taken whole, is left out of
    the sliced axes."""
    from onnx import numpy_helper

    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    shapes = {vi.name: value_dims(vi) for vi in [*m.graph.input, *m.graph.value_info, *m.graph.output]}
    changed = 0
    for node in m.graph.node:
        if node.op_type != "Slice" or len(node.input) < 4 or node.input[2] in inits:
            continue
        starts, axes = inits.get(node.input[1]), inits.get(node.input[3])
        steps = inits.get(node.input[4]) if len(node.input) > 4 else None
        src, dims = shapes.get(node.input[0]), shapes.get(node.output[0])
        if starts is None or axes is None or (len(node.input) > 4 and steps is None) or not src or not dims:
            raise ExportError(f"Slice {node.name}: cannot make its ends constant (starts, axes or steps computed "
                              f"at run time, or shapes {src} -> {dims} unknown)")
        steps = np.ones_like(starts) if steps is None else steps
        kept = []  # (start, end, axis, step) of the axes sliced
        for start, axis, step in zip(starts.tolist(), axes.tolist(), steps.tolist()):
            d, s = dims[axis], src[axis]
            if isinstance(d, int):
                kept.append((start, start + d * step, axis, step))
            elif not (d == s and start == 0 and step == 1):
                raise ExportError(f"Slice {node.name}: cannot make its ends constant on axis {axis} ({s} -> {d})")
        name = node.name or node.output[0]
        del node.input[1:]
        for part, values in zip(("starts", "ends", "axes", "steps"), zip(*kept)):
            m.graph.initializer.append(numpy_helper.from_array(np.array(values, np.int64), f"{name}_{part}"))
            node.input.append(f"{name}_{part}")
        changed += 1
    return changed


def _loop_shapes(m) -> int:
    """Give each ``Loop`` body's carried inputs and outputs the type and shape of the value that
    enters the loop (a ``lax.fori_loop`` carry keeps its shape; jax2onnx leaves the body's
    ranks only), so that shape inference knows the loop's results."""
    from onnx import helper

    infos = {vi.name: vi for vi in [*m.graph.input, *m.graph.value_info, *m.graph.output]}
    changed = 0
    for node in m.graph.node:
        if node.op_type != "Loop":
            continue
        body = next(helper.get_attribute_value(a) for a in node.attribute if a.name == "body")
        for k, state in enumerate(node.input[2:]):
            given = infos.get(state)
            if given is None or value_dims(given) is None:
                raise ExportError(f"Loop {node.name}: the shape of its carried value {state} is unknown")
            for vi in (body.input[2 + k], body.output[1 + k]):
                vi.type.CopyFrom(given.type)
            changed += 1
    return changed


def _explicit_pads(m) -> int:
    """``Conv`` ``auto_pad=SAME_UPPER`` (stride 1) -> explicit ``pads``, the most portable form
    (older TensorRT parsers and some edge runtimes handle only explicit padding)."""
    from onnx import helper

    kernels = {i.name: list(i.dims) for i in m.graph.initializer}
    changed = 0
    for node in m.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type != "Conv" or attrs.get("auto_pad", b"NOTSET") != b"SAME_UPPER":
            continue
        spatial = kernels[node.input[1]][2:]
        strides = attrs.get("strides", [1] * len(spatial))
        dilations = attrs.get("dilations", [1] * len(spatial))
        if any(st != 1 for st in strides):
            raise ExportError(f"Conv {node.name}: SAME padding with strides {strides} is not handled")
        total = [(k - 1) * d for k, d in zip(spatial, dilations)]
        pads = [t // 2 for t in total] + [t - t // 2 for t in total]  # SAME_UPPER: extra at the end
        keep = [a for a in node.attribute if a.name != "auto_pad"]
        del node.attribute[:]
        node.attribute.extend(keep + [helper.make_attribute("pads", pads)])
        changed += 1
    return changed


def _graphs(graph):
    """``graph`` and every subgraph under it (a ``Loop``'s body), depth first."""
    from onnx import AttributeProto

    yield graph
    for node in graph.node:
        for a in node.attribute:
            if a.type == AttributeProto.GRAPH:
                yield from _graphs(a.g)
            elif a.type == AttributeProto.GRAPHS:
                for g in a.graphs:
                    yield from _graphs(g)


def _shape_slices(m, opset: int) -> int:
    """``Shape`` with ``start``/``end`` (opset 15) -> ``Shape`` then ``Slice`` below opset 15.

    jax2onnx writes the attributes whatever the opset (a batch dimension read for the
    filters' edge padding, ``Shape(start=0, end=1)``); onnxruntime rejects them at opset 13.
    """
    from onnx import helper, numpy_helper

    if opset >= 15:
        return 0
    changed = 0
    for graph in _graphs(m.graph):
        for idx in reversed(range(len(graph.node))):
            node = graph.node[idx]
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            if node.op_type != "Shape" or not ({"start", "end"} & set(attrs)):
                continue
            start, end = int(attrs.get("start", 0)), int(attrs.get("end", np.iinfo(np.int64).max))
            name = node.name or node.output[0]
            full = f"{name}_full"
            bounds = [f"{name}_{k}" for k in ("starts", "ends", "axes")]
            for b, v in zip(bounds, (start, end, 0)):
                graph.initializer.append(numpy_helper.from_array(np.array([v], np.int64), b))
            out = node.output[0]
            del node.attribute[:]
            node.output[0] = full
            graph.node.insert(idx + 1, helper.make_node("Slice", [full, *bounds], [out], name=f"{name}_slice"))
            changed += 1
    return changed


def _boolean_wheres(m) -> int:
    """``Where(c, x, y)`` of bool ``x``, ``y`` -> ``Or(And(c, x), And(Not(c), y))``.

    Opset 9's ``Where`` takes any type, but onnxruntime has no bool kernel for it before opset
    16; Canny's non-maximum suppression picks among bool maps with ``jnp.where``.
    """
    import onnx
    from onnx import helper

    typed = onnx.shape_inference.infer_shapes(m)
    types = {vi.name: vi.type.tensor_type.elem_type for g in _graphs(typed.graph)
             for vi in [*g.input, *g.value_info, *g.output]}
    types.update({i.name: i.data_type for g in _graphs(typed.graph) for i in g.initializer})
    changed = 0
    for graph in _graphs(m.graph):
        for idx in reversed(range(len(graph.node))):
            node = graph.node[idx]
            if node.op_type != "Where" or types.get(node.input[1]) != onnx.TensorProto.BOOL:
                continue
            c, x, y = node.input
            name = node.name or node.output[0]
            graph.node.remove(node)
            for k, n in enumerate([
                helper.make_node("And", [c, x], [f"{name}_then"], name=f"{name}_then"),
                helper.make_node("Not", [c], [f"{name}_not"], name=f"{name}_not"),
                helper.make_node("And", [f"{name}_not", y], [f"{name}_else"], name=f"{name}_else"),
                helper.make_node("Or", [f"{name}_then", f"{name}_else"], [node.output[0]], name=name),
            ]):
                graph.node.insert(idx + k, n)
            changed += 1
    return changed


def _drop_empty_concat_inputs(m) -> int:
    """Drop the ``Concat`` inputs that are empty along its axis (by the converter's annotation).

    ``jnp.pad``'s edge mode (Canny's Sobel border) concatenates zero copies of the edge along
    the unpadded batch axis; the ``Reshape`` to that empty block would need a ``0`` target,
    which opset 13 reads as "copy the input's dimension". Its producers become dead nodes.
    """
    from onnx import helper

    shapes = {vi.name: value_dims(vi) for vi in [*m.graph.input, *m.graph.value_info, *m.graph.output]}
    changed = 0
    for node in m.graph.node:
        if node.op_type != "Concat":
            continue
        axis = next(helper.get_attribute_value(a) for a in node.attribute if a.name == "axis")
        keep = [i for i in node.input if (shapes.get(i) or [None] * (axis + 1))[axis] != 0]
        if keep and len(keep) < len(node.input):
            del node.input[:]
            node.input.extend(keep)
            changed += 1
    return changed


def _remove_dead(m) -> None:
    """Drop nodes whose outputs nobody reads, then initializers nobody reads, in the graph and
    in its subgraphs (a value a subgraph reads from the outer scope counts as read)."""
    while True:
        graphs = list(_graphs(m.graph))
        used = {o.name for g in graphs for o in g.output} | {i for g in graphs for n in g.node for i in n.input}
        dead = [(g, n) for g in graphs for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for g, n in dead:
            g.node.remove(n)
    for g in graphs:
        for init in [i for i in g.initializer if i.name not in used]:
            g.initializer.remove(init)


def _carry_loop_shapes(m) -> int:
    """Give each top-level ``Loop``'s carried results the shape of the value that enters the
    loop when its body's declared carried output has that shape (strict inference checks the
    body against it). ONNX's Loop inference leaves carried results unshaped (a carry may change
    shape between iterations; a ``lax.fori_loop`` carry cannot)."""
    from onnx import helper

    infos = {vi.name: vi for vi in [*m.graph.input, *m.graph.value_info]}
    changed = 0
    for node in m.graph.node:
        if node.op_type != "Loop":
            continue
        body = next(helper.get_attribute_value(a) for a in node.attribute if a.name == "body")
        for k, (state, out) in enumerate(zip(node.input[2:], node.output)):
            given = infos.get(state)
            dims = None if given is None else value_dims(given)
            if dims is None or dims != value_dims(body.output[1 + k]) or (out in infos and value_dims(infos[out])):
                continue
            vi = infos.get(out)
            if vi is None:
                vi = m.graph.value_info.add()
                vi.name = out
            vi.type.CopyFrom(given.type)
            changed += 1
    return changed


def _infer_value_info(m):
    """``m`` with its value_info (and its subgraphs') regenerated from scratch by strict ONNX
    shape inference, a ``Loop``'s carried results shaped by :func:`_carry_loop_shapes`."""
    import onnx

    def infer(model):
        return onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)

    bare = onnx.ModelProto()
    bare.CopyFrom(m)
    for graph in _graphs(bare.graph):
        del graph.value_info[:]
    inferred = infer(bare)
    while _carry_loop_shapes(inferred):  # again from scratch, with the loops' results as the only hints
        loops = {o for n in inferred.graph.node if n.op_type == "Loop" for o in n.output}
        hints = [vi for vi in inferred.graph.value_info if vi.name in loops]
        del bare.graph.value_info[:]
        bare.graph.value_info.extend(hints)
        inferred = infer(bare)
    return inferred
