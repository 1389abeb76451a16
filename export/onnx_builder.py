"""A small ONNX graph builder: named values in, named values out, weights as initializers.

Used where the export writes a graph directly instead of tracing torch code, so that every
node in the graph is one we chose (see `sampler_graph`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

_DTYPES = {
    np.dtype(np.float32): TensorProto.FLOAT,
    np.dtype(np.int64): TensorProto.INT64,
    np.dtype(np.bool_): TensorProto.BOOL,
}


def ir_version(opset: int) -> int:
    """The lowest ONNX IR version that carries `opset`, the one a graph of ours declares.

    `helper.make_model` writes the installed onnx library's newest IR version, which an older
    onnxruntime refuses (onnx 1.23 writes 14, onnxruntime 1.30 reads up to 13: a common GPU image),
    although the graph needs nothing newer than its opset; every runtime that implements the
    opset reads this one.
    """
    return helper.find_min_ir_version_for([helper.make_opsetid("", opset)])


class GraphBuilder:
    """Accumulates nodes and initializers; `op` returns the name of the new node's output."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self.inputs: list[onnx.ValueInfoProto] = []
        self.outputs: list[onnx.ValueInfoProto] = []
        self._count = 0
        self._constants: dict[tuple[str, bytes, tuple[int, ...]], str] = {}

    def _fresh(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def input(self, name: str, dtype: np.dtype | type, shape: Sequence[int | str]) -> str:
        self.inputs.append(helper.make_tensor_value_info(name, _DTYPES[np.dtype(dtype)], list(shape)))
        return name

    def output(self, value: str, name: str, dtype: np.dtype | type, shape: Sequence[int | str]) -> None:
        self.nodes.append(helper.make_node("Identity", [value], [name]))
        self.outputs.append(helper.make_tensor_value_info(name, _DTYPES[np.dtype(dtype)], list(shape)))

    def weight(self, array: np.ndarray, stem: str = "w") -> str:
        """A tensor stored in the graph (float32 or int64), shared by every node that names it."""
        array = np.ascontiguousarray(array)
        if array.dtype not in _DTYPES:
            raise TypeError(f"unsupported initializer dtype {array.dtype}")
        name = self._fresh(stem)
        self.initializers.append(numpy_helper.from_array(array, name))
        return name

    def const(self, array: Any, dtype: type = np.float32) -> str:
        """A small constant, stored once however often it is asked for."""
        array = np.asarray(array, dtype=dtype)
        key = (array.dtype.str, array.tobytes(), array.shape)
        if key not in self._constants:
            self._constants[key] = self.weight(array, "c")
        return self._constants[key]

    def op(self, op_type: str, *inputs: str, **attrs: Any) -> str:
        (out,) = self.op_n(op_type, inputs, 1, **attrs)
        return out

    def op_n(self, op_type: str, inputs: Sequence[str], outputs: int, **attrs: Any) -> list[str]:
        names = [self._fresh(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, list(inputs), names, **attrs))
        return names

    def model(self, opset: int, doc: str = "") -> onnx.ModelProto:
        graph = helper.make_graph(self.nodes, self.name, self.inputs, self.outputs, self.initializers, doc_string=doc)
        opsets = [helper.make_opsetid("", opset)]
        model = helper.make_model(graph, opset_imports=opsets, producer_name="rise-serve", ir_version=ir_version(opset))
        onnx.checker.check_model(model, full_check=True)
        return model
