"""What the diffusion head's small nodes cost, from timing-only variants of the written sampler.

    python bench/sampler_costs.py [--runs 40] [--batch 1] [--threads 2]

The shipped sampler graph (export/sampler_graph.py) is ~460 MatMuls and ~7 000 small nodes.
To see what a rewrite of the small nodes could win at most, this writes the same graph with
parts taken out and times all variants alternating run by run in one process (ONNX Runtime,
spinning workers, as a lone request runs):

- `shipped`: the graph rise-export writes.
- `no-matmul`: every MatMul replaced by a Gather of as many input columns as it has outputs
  (same shapes, almost no arithmetic): the time of everything but the products.
- `no-matmul, no windows`: that, also without each convolution's input windows (Pad, Gather,
  Reshape: the im2col).
- `no-matmul, no mish`, `no-matmul, no groupnorm` (its affine part kept), `no-matmul,
  groupnorm without affine`: what Mish, the normalisation and its affine part add to it.

The variants' actions are meaningless; only their times are used. Differences between rows
are upper bounds on what rewriting that part could save (a rewrite still does some work).
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from unittest import mock

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from common import cpu_flags, golden_checkpoint
from rise_serve.export import sampler_graph as written
from rise_serve.model.checkpoint import load_policy

WORK = Path("/tmp/rise-bench")


def _gather_instead_of_matmul(self, layer, x: str) -> str:
    """`_Writer.linear` with the MatMul replaced by a Gather of `out_channels` input columns."""
    g = self.g
    if layer.taps is not None:
        x = g.op("Pad", x, g.const([0, layer.pad, 0, 0, layer.pad, 0], np.int64))
        x = g.op("Gather", x, layer.taps, axis=1)
        x = g.op("Reshape", x, g.const([-1, layer.out_len, layer.width], np.int64))
    # the layer's input (windows or x itself) is `width` wide: take out_channels of its columns
    columns = g.const(np.arange(_bias_width(g, layer.bias)) % layer.width, np.int64)
    return g.op("Add", g.op("Gather", x, columns, axis=2), layer.bias)


def _no_windows(self, layer, x: str) -> str:
    """`_gather_instead_of_matmul` without the windows (Pad, Gather, Reshape): columns of x itself."""
    g = self.g
    taps = 1 if layer.taps is None else next(int(t.dims[1]) for t in g.initializers if t.name == layer.taps)
    columns = g.const(np.arange(_bias_width(g, layer.bias)) % (layer.width // taps), np.int64)
    out = g.op("Gather", x, columns, axis=2)
    if _strided(g, layer):  # the down-sampling halves the rows
        out = g.op("Slice", out, g.const([0], np.int64), g.const([layer.out_len], np.int64), g.const([1], np.int64))
    return g.op("Add", out, layer.bias)


def _strided(g, layer) -> bool:
    if layer.taps is None:
        return False
    rows = next(numpy_helper.to_array(t) for t in g.initializers if t.name == layer.taps)
    return len(rows) > 1 and int(rows[1, 0] - rows[0, 0]) > 1


def _bias_width(g, name: str) -> int:
    return next(int(t.dims[0]) for t in g.initializers if t.name == name)


def _identity_mish(self, x: str) -> str:
    return x


def _affine_only(self, norm, x: str, length: int) -> str:
    return self.g.op("Add", self.g.op("Mul", x, norm.gamma), norm.beta)


def _norm_without_affine(self, norm, x: str, length: int) -> str:
    return self.normalise(norm, x, length)


VARIANTS: dict[str, dict[str, Callable]] = {
    "shipped": {},
    "no-matmul": {"linear": _gather_instead_of_matmul},
    "no-matmul, no windows": {"linear": _no_windows},
    "no-matmul, no mish": {"linear": _gather_instead_of_matmul, "mish": _identity_mish},
    "no-matmul, no groupnorm": {"linear": _gather_instead_of_matmul, "group_norm": _affine_only},
    "no-matmul, groupnorm without affine": {"linear": _gather_instead_of_matmul, "group_norm": _norm_without_affine},
}


@contextlib.contextmanager
def _writer_with(methods: dict[str, Callable]) -> Iterator[None]:
    with contextlib.ExitStack() as stack:
        for name, method in methods.items():
            stack.enter_context(mock.patch.object(written._Writer, name, method))
        yield


def _session(path: Path, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1")
    so.add_session_config_entry("session.force_spinning_stop", "1")
    so.log_severity_level = 3  # the variants leave initializers unused; ONNX Runtime warns about each
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=40, help="timed runs of each variant, alternating")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    decoder = load_policy(golden_checkpoint(WORK / "golden.ckpt")).eval().action_decoder
    horizon = decoder.horizon
    sessions, nodes = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, methods in VARIANTS.items():
            with _writer_with(methods):
                model = written.sampler_graph(decoder.model, decoder.schedule, horizon, 17)
            path = Path(tmp) / f"variant-{len(sessions)}.onnx"
            onnx.save(model, path)
            nodes[name], sessions[name] = len(model.graph.node), _session(path, args.threads)
    rng = np.random.default_rng(0)
    readout_width = sessions["shipped"].get_inputs()[0].shape[1]
    feed = {
        "readout": rng.standard_normal((args.batch, readout_width)).astype(np.float32),
        "noise": rng.standard_normal((args.batch, horizon, decoder.action_dim)).astype(np.float32),
    }
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(args.runs):
        for name, session in sessions.items():
            session.run(None, feed)  # the previous variant's data out of the caches
            start = time.perf_counter()
            session.run(None, feed)
            times[name].append((time.perf_counter() - start) * 1e3)
            time.sleep(0.02)
    print(f"CPU: {cpu_flags()}")
    print(f"batch {args.batch}, {args.threads} threads, {args.runs} runs per variant, alternating\n")
    print("| variant | nodes | p25 ms | median ms | median share of shipped |")
    print("|---|---|---|---|---|")
    shipped = float(np.median(times["shipped"]))
    for name, values in times.items():
        median, p25 = float(np.median(values)), float(np.percentile(values, 25))
        print(f"| {name} | {nodes[name]} | {p25:.2f} | {median:.2f} | {100 * median / shipped:.0f} % |")


if __name__ == "__main__":
    main()
