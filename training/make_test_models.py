#!/usr/bin/env python3
"""Writes the tiny ONNX fixtures of the CNN detector's error tests
(tests/data/*.onnx): models with the wrong interface, or one that
declares the right one and fails when it runs. Run once; the outputs
are committed.

    python training/make_test_models.py tests/data
"""
import os
import sys

import onnx
from onnx import TensorProto, helper


def identity_model(input_shape, outputs, path, metadata=None):
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, input_shape)
    nodes, outs = [], []
    for name, shape in outputs:
        # ReduceMean to a scalar, then Expand to the output shape: valid for any input.
        nodes.append(helper.make_node("ReduceMean", ["image"], [name + "_m"], keepdims=0))
        shape_name = name + "_shape"
        nodes.append(
            helper.make_node(
                "Constant", [], [shape_name],
                value=helper.make_tensor(shape_name + "_v", TensorProto.INT64, [len(shape)], shape),
            )
        )
        nodes.append(helper.make_node("Expand", [name + "_m", shape_name], [name]))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shape))
    graph = helper.make_graph(nodes, "fixture", [inp], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, path)


def fails_at_run_model(path):
    """The right interface, but `corners` comes out [1, 4, 3] at run time:
    its shape is computed from the input (0 * mean + [1, 4, 3]), so no
    check at load can see it. The detector's warm-up inference must."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 120, 160])
    const = lambda name, dims, vals, dtype=TensorProto.INT64: helper.make_node(
        "Constant", [], [name], value=helper.make_tensor(name + "_v", dtype, dims, vals)
    )
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], keepdims=0),
        const("zero", [], [0.0], TensorProto.FLOAT),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Cast", ["m0"], ["m0i"], to=TensorProto.INT64),
        const("wrong", [3], [1, 4, 3]),
        helper.make_node("Add", ["m0i", "wrong"], ["shape"]),
        helper.make_node("Expand", ["m", "shape"], ["corners"]),
        const("cshape", [2], [1, 4]),
        helper.make_node("Expand", ["m", "cshape"], ["confidence"]),
    ]
    outs = [
        helper.make_tensor_value_info("corners", TensorProto.FLOAT, [1, 4, 2]),
        helper.make_tensor_value_info("confidence", TensorProto.FLOAT, [1, 4]),
    ]
    graph = helper.make_graph(nodes, "fixture", [inp], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)


def main(folder):
    os.makedirs(folder, exist_ok=True)
    # A grayscale input: [1, 1, 120, 160] instead of [1, 3, H, W].
    identity_model([1, 1, 120, 160], [("corners", [1, 4, 2]), ("confidence", [1, 4])], os.path.join(folder, "wrong_input_shape.onnx"))
    # Right input, but no `corners` output.
    identity_model([1, 3, 120, 160], [("points", [1, 4, 2]), ("confidence", [1, 4])], os.path.join(folder, "no_corners_output.onnx"))
    # Right interface, constant output (0.5 everywhere): a plumbing check.
    identity_model([1, 3, 120, 160], [("corners", [1, 4, 2]), ("confidence", [1, 4])], os.path.join(folder, "constant_output.onnx"))
    # Right interface, but a normalisation that divides by zero.
    identity_model([1, 3, 120, 160], [("corners", [1, 4, 2]), ("confidence", [1, 4])], os.path.join(folder, "zero_std.onnx"), {"deep_ibvs.std": "0"})
    # Right interface as declared, wrong output at run time.
    fails_at_run_model(os.path.join(folder, "fails_at_run.onnx"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "tests/data")
