"""The readout transformer written directly as an ONNX graph, with the work that does not depend
on the input done at export.

(tokens [B, N, C], pos [B, N, C], padding_mask [B, N] bool) -> readout [B, C]; the same
arithmetic as `model.transformer.Transformer` with one learned query, rearranged:

- Encoder self-attention: queries and keys come from the same input, so their projections
  are one MatMul with the [C, 2C] stacked weight; the 1/sqrt(head_dim) score scale is folded
  into the query weight (a power of two for the official 64-wide heads, so exactly).
- The padding mask is one additive 0 / -inf bias shared by every layer.
- Decoder: its target starts at zero and its query is a constant, so the decoder's
  self-attention block and the cross-attention query are constants computed at export.
  With a constant query q_h per head, the scores q_h . (W_k,h m + b_k,h) are m . (W_k,h^T q_h)
  plus a per-head constant that softmax ignores: one [C, H] matrix replaces the key
  projection. The weights sum to one, so the attended value is W_v,h (sum_n p_hn m_n) + b_v,h:
  the value projection runs on H vectors instead of N tokens.

Only rounding changes; the export's parity check bounds the difference against eager.
"""

from __future__ import annotations

import math

import numpy as np
import onnx
import torch

from ..model.transformer import MultiheadAttention, Transformer, TransformerDecoderLayer, TransformerEncoderLayer
from .onnx_builder import GraphBuilder


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32)


class _Writer:
    def __init__(self, g: GraphBuilder, transformer: Transformer):
        self.g = g
        attn = transformer.decoder.layers[0].multihead_attn
        self.width, self.heads = attn.embed_dim, attn.num_heads
        self.head_dim = self.width // self.heads

    def linear(self, x: str, weight: np.ndarray, bias: np.ndarray) -> str:
        """x @ weight.T + bias, for a torch-layout [out, in] weight."""
        g = self.g
        return g.op("Add", g.op("MatMul", x, g.weight(np.ascontiguousarray(weight.T))), g.weight(bias, "b"))

    def layer_norm(self, x: str, norm: torch.nn.LayerNorm) -> str:
        g = self.g
        return g.op(
            "LayerNormalization",
            x,
            g.weight(_array(norm.weight), "gamma"),
            g.weight(_array(norm.bias), "beta"),
            axis=-1,
            epsilon=norm.eps,
        )

    def split_heads(self, x: str, perm: list[int]) -> str:
        """[B, N, H * D] -> [B, N, H, D] -> transposed by `perm`."""
        g = self.g
        split = g.op("Reshape", x, g.const([0, 0, self.heads, self.head_dim], np.int64))
        return g.op("Transpose", split, perm=perm)

    def encoder_layer(self, layer: TransformerEncoderLayer, src: str, pos: str, mask_bias: str) -> str:
        g, attn = self.g, layer.self_attn
        w_q, w_k, w_v = _array(attn.in_proj_weight).reshape(3, self.width, self.width)
        b_q, b_k, b_v = _array(attn.in_proj_bias).reshape(3, self.width)
        scale = np.float32(1.0 / math.sqrt(self.head_dim))
        qk = self.linear(g.op("Add", src, pos), np.concatenate([w_q * scale, w_k]), np.concatenate([b_q * scale, b_k]))
        qk = g.op("Reshape", qk, g.const([0, 0, 2 * self.heads, self.head_dim], np.int64))
        q, k = g.op_n(
            "Split", [g.op("Transpose", qk, perm=[0, 2, 1, 3]), g.const([self.heads] * 2, np.int64)], 2, axis=1
        )
        v = self.split_heads(self.linear(src, w_v, b_v), [0, 2, 1, 3])  # [B, H, N, D]
        scores = g.op("Add", g.op("MatMul", q, g.op("Transpose", k, perm=[0, 1, 3, 2])), mask_bias)  # [B, H, N, N]
        attended = g.op("MatMul", g.op("Softmax", scores, axis=-1), v)  # [B, H, N, D]
        merged = g.op("Reshape", g.op("Transpose", attended, perm=[0, 2, 1, 3]), g.const([0, 0, self.width], np.int64))
        out = self.linear(merged, _array(attn.out_proj.weight), _array(attn.out_proj.bias))
        src = self.layer_norm(g.op("Add", src, out), layer.norm1)
        return self.layer_norm(g.op("Add", src, self.ffn(layer, src)), layer.norm2)

    def ffn(self, layer: TransformerEncoderLayer | TransformerDecoderLayer, x: str) -> str:
        hidden = self.g.op("Relu", self.linear(x, _array(layer.linear1.weight), _array(layer.linear1.bias)))
        return self.linear(hidden, _array(layer.linear2.weight), _array(layer.linear2.bias))

    def decoder_layer(
        self,
        layer: TransformerDecoderLayer,
        target: np.ndarray,
        query_pos: np.ndarray,
        memory: str,
        pos: str,
        mask_bias: str,
    ) -> str:
        """`target` [1, C] is the (constant) decoder input; returns the layer output [B, 1, C]."""
        g = self.g
        with torch.no_grad():
            tgt = torch.from_numpy(target)[:, None]  # [L=1, 1, C]
            query = torch.from_numpy(query_pos)[:, None]
            tgt = layer.norm1(tgt + layer.self_attn(tgt + query, tgt + query, tgt))
            cross_query = _attention_query(layer.multihead_attn, tgt + query)  # [H, D], scaled
        attn = layer.multihead_attn
        w_k = _array(attn.in_proj_weight)[self.width : 2 * self.width].reshape(self.heads, self.head_dim, self.width)
        key_weight = np.einsum("hd,hdc->ch", cross_query, w_k)  # [C, H]
        keys = g.op("Add", memory, pos)
        scores = g.op("Transpose", g.op("MatMul", keys, g.weight(key_weight)), perm=[0, 2, 1])  # [B, H, N]
        scores = g.op("Add", scores, g.op("Squeeze", mask_bias, g.const([1], np.int64)))
        pooled = g.op("MatMul", g.op("Softmax", scores, axis=-1), memory)  # [B, H, C]: sum_n p_hn m_n
        w_v = _array(attn.in_proj_weight)[2 * self.width :].reshape(self.heads, self.head_dim, self.width)
        value_weight = np.ascontiguousarray(w_v.transpose(0, 2, 1))[None]  # [1, H, C, D]
        values = g.op("MatMul", g.op("Unsqueeze", pooled, g.const([2], np.int64)), g.weight(value_weight))
        values = g.op("Reshape", values, g.const([-1, 1, self.width], np.int64))  # [B, 1, H * D]
        values = g.op("Add", values, g.weight(_array(attn.in_proj_bias)[2 * self.width :], "b"))
        cross = self.linear(values, _array(attn.out_proj.weight), _array(attn.out_proj.bias))
        out = self.layer_norm(g.op("Add", g.weight(_array(tgt[0]), "target"), cross), layer.norm2)  # [B, 1, C]
        return self.layer_norm(g.op("Add", out, self.ffn(layer, out)), layer.norm3)


def _attention_query(attn: MultiheadAttention, query: torch.Tensor) -> np.ndarray:
    """The scaled, per-head query projection of one [1, 1, C] query: [H, D]."""
    w_q = attn.in_proj_weight[: attn.embed_dim]
    b_q = attn.in_proj_bias[: attn.embed_dim]
    q = torch.nn.functional.linear(query, w_q, b_q) / math.sqrt(attn.head_dim)
    return _array(q.reshape(attn.num_heads, attn.head_dim))


def is_writable(transformer: Transformer) -> bool:
    """The decoder rewrite assumes RISE's single decoder layer (its input is then a constant)."""
    return len(transformer.decoder.layers) == 1


def transformer_graph(transformer: Transformer, query_embed: torch.Tensor, opset: int) -> onnx.ModelProto:
    """The readout transformer as one ONNX model: tokens, pos, padding_mask -> readout."""
    if not is_writable(transformer):
        raise ValueError("the written transformer graph needs exactly one decoder layer (RISE's configuration)")
    g = GraphBuilder("rise_transformer")
    writer = _Writer(g, transformer)
    width = writer.width
    tokens = g.input("tokens", np.float32, ["batch", "tokens", width])
    pos = g.input("pos", np.float32, ["batch", "tokens", width])
    mask = g.input("padding_mask", np.bool_, ["batch", "tokens"])
    bias = g.op("Where", mask, g.const(-np.inf), g.const(0.0))  # [B, N]
    mask_bias = g.op("Unsqueeze", bias, g.const([1, 2], np.int64))  # [B, 1, 1, N]
    memory = tokens
    for layer in transformer.encoder.layers:
        memory = writer.encoder_layer(layer, memory, pos, mask_bias)
    query_pos = _array(query_embed)  # [1, C]
    out = writer.decoder_layer(
        transformer.decoder.layers[0], np.zeros_like(query_pos), query_pos, memory, pos, mask_bias
    )
    out = writer.layer_norm(out, transformer.decoder.norm)
    readout = g.op("Reshape", out, g.const([-1, width], np.int64))
    g.output(readout, "readout", np.float32, ["batch", width])
    return g.model(opset, doc=__doc__ or "")
