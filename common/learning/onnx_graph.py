"""The ONNX Runtime backend: the network rebuilt as an ONNX graph from a snapshot's raw tensors, no torch.

build_graph() writes the same computation as common/learning/model.py's torch modules (eval mode:
dropout is the identity) with the `onnx` helper API, node by node, from the parameter arrays named
and shaped as common/learning/config.tensor_shapes() says. OnnxNet runs it in an in-memory ONNX
Runtime session. Input "x": standardised windows (N, T, C) float32; output "y": the standardised
network output (N, 3) float32. The normalisation and the prior stay outside the graph, in the numpy
code both backends share (common/learning/predictor.py), so they have one definition.

The graph is checked against the torch model on the snapshot's probe windows whenever it is loaded
(Predictor.from_snapshot) and by tests/test_onnx.py for both architectures.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from odomlearn.common.learning.config import ModelConfig, tensor_shapes

OPSET = 17  # ReduceMean still takes its axes as an attribute; every op here is older
IR_VERSION = 8  # the IR of opset 17: loadable by any ONNX Runtime since 1.12
INPUT, OUTPUT = "x", "y"


class _Graph:
    """A small builder over onnx.helper: parameter initialisers, constants and auto-named nodes."""

    def __init__(self, params: Mapping[str, np.ndarray]) -> None:
        from onnx import NodeProto, TensorProto, helper, numpy_helper

        self.helper, self.numpy_helper = helper, numpy_helper
        self.params = params
        self.nodes: list[NodeProto] = []
        self.inits: list[TensorProto] = []
        self.done: set[str] = set()

    def param(self, name: str) -> str:
        if name not in self.done:
            self.inits.append(self.numpy_helper.from_array(np.ascontiguousarray(self.params[name], np.float32), name))
            self.done.add(name)
        return name

    def const(self, name: str, values: list[int]) -> str:
        if name not in self.done:
            self.inits.append(self.numpy_helper.from_array(np.asarray(values, dtype=np.int64), name))
            self.done.add(name)
        return name

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        out = f"{op_type.lower()}_{len(self.nodes)}"
        self.nodes.append(self.helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def conv(self, x: str, layer: str, kernel: int, stride: int) -> str:
        """torch Conv2d(kernel=(kernel, 1), stride=(stride, 1), padding=(kernel // 2, 0))."""
        pad = kernel // 2
        w, b = self.param(f"{layer}.weight"), self.param(f"{layer}.bias")
        return self.op("Conv", x, w, b, kernel_shape=[kernel, 1], strides=[stride, 1], pads=[pad, 0, pad, 0])

    def dense(self, x: str, layer: str) -> str:
        """torch Linear: x · Wᵀ + b."""
        return self.op("Gemm", x, self.param(f"{layer}.weight"), self.param(f"{layer}.bias"), transB=1)


def _remnet2d(g: _Graph, cfg: ModelConfig) -> str:
    h = g.op("Relu", g.conv(g.op("Unsqueeze", INPUT, g.const("axis_1", [1])), "stem", cfg.K, 1))  # (N, F, T, C)
    for i in range(cfg.N):
        res, red = f"rrms.{i}.0", f"rrms.{i}.1"
        c = g.op("Relu", g.conv(h, f"{res}.conv", cfg.K, 1))
        w = g.op("ReduceMean", c, axes=[2, 3], keepdims=0)  # squeeze: pool over T and C
        w = g.op("Sigmoid", g.dense(g.op("Relu", g.dense(w, f"{res}.se.fc1")), f"{res}.se.fc2"))
        h = g.op("Add", h, g.op("Mul", c, g.op("Unsqueeze", w, g.const("axes_2_3", [2, 3]))))
        h = g.op("Relu", g.op("Add", g.conv(h, f"{red}.wide", cfg.K, 2), g.conv(h, f"{red}.narrow", 1, 2)))
    return g.dense(g.op("Flatten", h, axis=1), "head")


def _ffnn(g: _Graph, cfg: ModelConfig) -> str:
    h = g.op("Flatten", INPUT, axis=1)
    for i in range(cfg.layers):
        h = g.op("Relu", g.dense(h, f"net.{2 * i}"))
    return g.dense(h, f"net.{2 * cfg.layers + 1}")


def build_graph(cfg: ModelConfig, params: Mapping[str, np.ndarray]) -> bytes:
    """The serialized ONNX model of `cfg` with these parameters (names and shapes of tensor_shapes(cfg))."""
    from onnx import TensorProto, checker, helper

    shapes = tensor_shapes(cfg)
    for name, shape in shapes.items():
        if tuple(np.shape(params[name])) != shape:
            raise ValueError(f"{name}: shape {np.shape(params[name])}, expected {shape}")
    g = _Graph(params)
    last = {"remnet2d": _remnet2d, "ffnn": _ffnn}[cfg.arch](g, cfg)
    g.nodes.append(helper.make_node("Identity", [last], [OUTPUT]))
    graph = helper.make_graph(
        g.nodes,
        f"odomlearn_{cfg.arch}",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["N", cfg.T, cfg.C])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["N", 3])],
        g.inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION, producer_name="odomlearn"
    )
    checker.check_model(model)
    return model.SerializeToString()


class OnnxNet:
    """The ONNX Runtime backend of common/learning/predictor.Predictor (same call as model.TorchNet):
    standardised (B, T, C) float32 windows in, standardised (B, 3) float32 outputs out."""

    name = "onnx"

    def __init__(self, model: bytes, threads: int = 1) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads  # 1: the caller's thread does the work, no pool
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # shared cores: no busy-waiting
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        self._run = self.session.run

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self._run([OUTPUT], {INPUT: x})[0]
