"""Each stage's arithmetic as a list of matrix products, and the time sgemm alone needs for it.

A stage's floor is the time the fastest of three sgemm runs (torch.matmul, i.e. MKL, and
ONNX Runtime's MLAS MatMul with pre-packed weights, its workers sleeping or busy-waiting
between products as the bundle's runs do) takes for exactly the stage's products, run back
to back with a separate weight matrix per layer as the stage has them, so the weights stream
through the caches as they must in the real stage (the U-Net reads its 56 MB of convolution
weights once per DDIM step). The "hot" floor shares one weight matrix per shape, far fewer
distinct bytes: the rate these shapes reach when the weights stay in cache, which no fp32
implementation of the stage can have at batch 1.

- diffusion: every Conv1d / ConvTranspose1d call of the U-Net over all DDIM steps, taken
  from the eager model with forward hooks, plus the once-per-request FiLM product of the
  readout. The step-embedding MLP and the timestep half of the FiLM are input independent
  (computed at export), so they are not counted.
- transformer: the encoder layers' projections, attention products and FFN for the frame's
  token count, and the decoder's products that depend on the input (its target starts at
  zero, so its self-attention and query are constants).
- encoder: for every sparse convolution and kernel offset, one [pairs, C_in] x [C_in, C_out]
  product over the kernel-map pairs present in the frame's coordinates (`conv_work`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class Gemm:
    """C[batch, m, n] = A[batch, m, k] @ B[batch, k, n]; `weight` says B is a layer's parameter."""

    m: int
    k: int
    n: int
    batch: int = 1
    weight: bool = True  # False: B is an activation (attention), not a parameter
    layer: object = None  # products naming the same layer share one weight matrix

    @property
    def flops(self) -> int:
        return 2 * self.batch * self.m * self.k * self.n


def total_flops(gemms: Sequence[Gemm]) -> int:
    return sum(g.flops for g in gemms)


# ---- what each stage computes -------------------------------------------------------------


def unet_gemms(decoder, readout: torch.Tensor, noise: torch.Tensor) -> list[Gemm]:
    """The U-Net's convolution products over a whole chunk, recorded from one eager run."""
    recorded: list[Gemm] = []

    def conv_hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        batch, cin, length = inputs[0].shape
        if isinstance(module, nn.ConvTranspose1d):  # every input row times [C_in, k * C_out]
            recorded.append(Gemm(batch * length, cin, module.kernel_size[0] * module.out_channels, layer=id(module)))
        else:
            k = module.kernel_size[0]
            recorded.append(Gemm(batch * output.shape[2], cin * k, module.out_channels, layer=id(module)))

    handles = [
        m.register_forward_hook(conv_hook)
        for m in decoder.model.modules()
        if isinstance(m, nn.Conv1d | nn.ConvTranspose1d)
    ]
    try:
        with torch.inference_mode():
            decoder.predict_action(readout, noise)
    finally:
        for handle in handles:
            handle.remove()
    step_dim = decoder.model.diffusion_step_encoder[1].in_features
    film = [m[1] for m in decoder.model.modules() if isinstance(m, nn.Sequential) and _is_film(m)]
    readout_width = film[0].in_features - step_dim
    recorded.append(Gemm(readout.shape[0], readout_width, sum(lin.out_features for lin in film), layer="film"))
    return recorded


def _is_film(module: nn.Sequential) -> bool:
    return len(module) == 2 and isinstance(module[0], nn.Mish) and isinstance(module[1], nn.Linear)


def transformer_gemms(config, batch: int, tokens: int) -> list[Gemm]:
    e, f, h = config.hidden_dim, config.dim_feedforward, config.nheads
    d, rows = e // h, batch * tokens
    gemms = []
    for i in range(config.num_encoder_layers):
        gemms += [
            Gemm(rows, e, 2 * e, layer=(i, "qk")),  # queries and keys (same input)
            Gemm(rows, e, e, layer=(i, "v")),
            Gemm(tokens, d, tokens, batch * h, weight=False),  # scores
            Gemm(tokens, tokens, d, batch * h, weight=False),  # weighted values
            Gemm(rows, e, e, layer=(i, "out")),
            Gemm(rows, e, f, layer=(i, "ffn1")),
            Gemm(rows, f, e, layer=(i, "ffn2")),
        ]
    for i in range(config.num_decoder_layers):
        gemms += [
            Gemm(rows, e, h, layer=(i, "dec-scores")),  # scores against the constant query
            Gemm(h, tokens, e, batch, weight=False),  # attention-weighted memory per head
            Gemm(batch, e, d, h, layer=(i, "dec-v")),  # value projection of the pooled memory
            Gemm(batch, e, e, layer=(i, "dec-out")),
            Gemm(batch, e, f, layer=(i, "dec-ffn1")),
            Gemm(batch, f, e, layer=(i, "dec-ffn2")),
        ]
    return gemms


def encoder_gemms(encoder: nn.Module, clouds: Sequence) -> tuple[list[Gemm], float]:
    """One [pairs, C_in] x [C_in, C_out] product per sparse convolution and kernel offset, over
    the kernel-map pairs present for these clouds (`model.sparse.flops.conv_work`), and how full
    the 3x3x3 maps are (pairs present / output voxels x 27)."""
    from rise_serve.model.batching import collate
    from rise_serve.model.sparse.flops import conv_work

    work = conv_work(encoder, collate(clouds, torch.device("cpu")), len(clouds), [c.coords for c in clouds])
    gemms = [
        Gemm(m, k, n, layer=(w.name, offset))
        for w in work
        for offset, (m, k, n) in zip(w.offsets, w.gemm_shapes(), strict=True)
        if m
    ]
    cubes = [w for w in work if w.kernel_size == 3]
    fill = sum(w.num_pairs for w in cubes) / max(1, sum(w.num_out * 27 for w in cubes))
    return gemms, fill


# ---- how long sgemm needs for them --------------------------------------------------------


Operands = list[tuple[np.ndarray, np.ndarray, bool]]  # A, B, B is a parameter


def _operands(gemms: Sequence[Gemm], hot: bool) -> Operands:
    """Inputs are shared per shape (activations are small and stay in cache); weights are one
    array per layer (`hot=False`, as the stage streams them) or one per shape (`hot=True`)."""
    rng = np.random.default_rng(0)
    inputs: dict[tuple, np.ndarray] = {}
    weights: dict[tuple, np.ndarray] = {}
    out = []
    for g in gemms:
        a = inputs.setdefault((g.batch, g.m, g.k), rng.standard_normal((g.batch, g.m, g.k)).astype(np.float32))
        shape = (g.batch, g.k, g.n)
        key = (shape,) if hot or not g.weight else (shape, g.layer)
        b = weights.setdefault(key, (rng.standard_normal(shape) * 0.02).astype(np.float32))
        out.append((a, b, g.weight))
    return out


def _squeeze(array: np.ndarray) -> np.ndarray:
    return array[0] if len(array) == 1 else array


def torch_runner(operands: Operands, threads: int) -> Callable[[], None]:
    pairs = [(torch.from_numpy(_squeeze(a)), torch.from_numpy(_squeeze(b))) for a, b, _ in operands]

    def once() -> None:
        torch.set_num_threads(threads)
        for a, b in pairs:
            torch.matmul(a, b)

    return once


def ort_runner(operands: Operands, threads: int, spin: bool = False) -> Callable[[], None]:
    """The same products as one ONNX Runtime graph of independent MatMuls: parameters are
    initializers (pre-packed, as the bundle's weights are); session options as the bundle's.
    spin: workers busy-wait between products, as in the bundle's exclusive runs (`--spin alone`),
    and stop when the run returns, so they take no core from what runs next."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from rise_serve.export.onnx_builder import ir_version

    nodes, inputs, outputs, inits, feed = [], [], [], [], {}
    names: dict[int, str] = {}
    for i, (a, b, parameter) in enumerate(operands):
        for array, prefix, store in ((a, "x", None), (b, "w", inits if parameter else None)):
            if id(array) not in names:
                names[id(array)] = f"{prefix}{len(names)}"
                value = _squeeze(array)
                if store is None:
                    feed[names[id(array)]] = value
                    inputs.append(helper.make_tensor_value_info(names[id(array)], TensorProto.FLOAT, list(value.shape)))
                else:
                    store.append(numpy_helper.from_array(value, names[id(array)]))
        nodes.append(helper.make_node("MatMul", [names[id(a)], names[id(b)]], [f"y{i}"]))
        outputs.append(helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, None))
    model = helper.make_model(
        helper.make_graph(nodes, "gemms", inputs, outputs, inits),
        opset_imports=[helper.make_opsetid("", 17)],
        ir_version=ir_version(17),  # as the bundle's graphs: an older onnxruntime reads it too
    )
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    options.add_session_config_entry("session.force_spinning_stop", "1")
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    return lambda: session.run(None, feed)


def spinning_ort_runner(operands: Operands, threads: int) -> Callable[[], None]:
    return ort_runner(operands, threads, spin=True)


ENGINES: dict[str, Callable[[Operands, int], Callable[[], None]]] = {
    "torch": torch_runner,
    "onnxruntime": ort_runner,
    "onnxruntime-spinning": spinning_ort_runner,
}


@dataclass(frozen=True)
class Floor:
    gflop: float
    ms: float  # fastest engine, each layer's own weight (streamed as in the stage)
    engine: str
    hot_ms: float  # fastest engine, one weight per shape (stays in cache)

    @property
    def rate(self) -> float:
        """GFLOP/s."""
        return self.gflop / self.ms * 1e3

    @property
    def hot_rate(self) -> float:
        return self.gflop / self.hot_ms * 1e3


class FloorTimer:
    """Runs a stage's products alone, each engine with weights streamed (one per layer, as in
    the stage) and hot (one per shape, stays in cache); call `once()` between runs of the stage
    itself so that both see the same machine, then read `result()`."""

    def __init__(self, gemms: Sequence[Gemm], threads: int):
        self.gflop = total_flops(gemms) / 1e9
        streamed, hot = _operands(gemms, hot=False), _operands(gemms, hot=True)
        self.runners = {
            (engine, mode): make(operands, threads)
            for engine, make in ENGINES.items()
            for mode, operands in (("streamed", streamed), ("hot", hot))
        }
        self.times: dict[tuple[str, str], list[float]] = {key: [] for key in self.runners}
        for run in self.runners.values():
            run()  # warm-up: ONNX Runtime pre-packs on the first run

    def once(self, modes: tuple[str, ...] = ("streamed", "hot")) -> None:
        for key, run in self.runners.items():
            if key[1] in modes:
                start = time.perf_counter()
                run()
                self.times[key].append((time.perf_counter() - start) * 1e3)

    def result(self) -> Floor:
        medians = {key: float(np.median(t)) for key, t in self.times.items() if t}
        streamed = {engine: ms for (engine, mode), ms in medians.items() if mode == "streamed"}
        hot = [ms for (_, mode), ms in medians.items() if mode == "hot"]
        engine = min(streamed, key=streamed.__getitem__)
        return Floor(self.gflop, streamed[engine], engine, min(hot) if hot else float("nan"))
