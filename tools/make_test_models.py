"""Writes the tiny ONNX models the Rust tests use (tests/data/). Run from the repository root:

    .venv/bin/python tools/make_test_models.py

* ``tiny_disp.onnx``: input ``image`` [1, 3, 32, 48] -> ``disp`` [1, 1, 32, 48] = the mean of
  the three channels, a known function, so the whole chain (load, resize, run, upsample,
  convert, mask) can be checked against a closed form. Metadata as the export script writes.
* ``wrong_input.onnx``: a one-channel input, which edam must refuse with a clear error.
"""

import os

import onnx
from onnx import TensorProto, helper

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "data")


def model(name: str, channels: int, meta: dict) -> None:
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, channels, 32, 48])
    y = helper.make_tensor_value_info("disp", TensorProto.FLOAT, [1, 1, 32, 48])
    node = helper.make_node("ReduceMean", ["image"], ["disp"], axes=[1], keepdims=1)
    graph = helper.make_graph([node], name, [x], [y])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="edam-tests")
    m.ir_version = 8
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.checker.check_model(m)
    onnx.save(m, os.path.join(OUT, name))


os.makedirs(OUT, exist_ok=True)
meta = {"height": 32, "width": 48, "metres_per_unit": 0.05, "min_depth": 0.1, "max_depth": 100, "loss": "test"}
model("tiny_disp.onnx", 3, meta)
model("wrong_input.onnx", 1, meta)
print("wrote", os.path.abspath(OUT))
